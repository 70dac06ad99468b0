//! The `learner` binary: a thin shell over [`vsn_learner::cli`].

fn main() -> std::process::ExitCode {
    vsn_learner::cli::main()
}
