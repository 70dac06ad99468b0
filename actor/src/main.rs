//! The `actor` binary: a thin shell over [`vsn_actor::cli`].

// mimalloc: burn allocates and frees many tensor buffers per pass, which glibc's allocator serves slowly.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    vsn_actor::cli::main()
}
