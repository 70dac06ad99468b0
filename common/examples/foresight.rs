//! Where the oracle's lead comes from: the greedy rule, the planner that sees only the present with each of its
//! predictions, the oracle that knows the true tracks of the present objects only, and the oracle, on the same
//! held-out episodes, each paired against greedy. `target/release/examples/foresight [FIRST_SEED] [EPISODES]`
//! (seeds 1–100 by default, the README's held-out seeds), on the default scenario or `SCENARIO=path.toml`.

use vsn_common::ScenarioConfig;
use vsn_common::eval::{NamedPolicy, evaluate, format_table, pair_with};
use vsn_common::oracle::{Foresight, Oracle};
use vsn_common::planner::{Motion, Planner};
use vsn_common::policy::Baseline;

fn main() {
    let mut args = std::env::args().skip(1);
    let first: u64 = args.next().map_or(1, |s| s.parse().expect("FIRST_SEED is a number"));
    let episodes: u64 = args.next().map_or(100, |s| s.parse().expect("EPISODES is a number"));
    let scenario = match std::env::var("SCENARIO") {
        Ok(path) => ScenarioConfig::from_file(std::path::Path::new(&path)).expect("a scenario file"),
        Err(_) => ScenarioConfig::default(),
    };
    let seeds: Vec<u64> = (first..first + episodes).collect();
    let planner = |name: &str, motion: Motion| NamedPolicy {
        name: format!("planner, {name}"),
        factory: Box::new(move || Box::new(Planner::new(motion))),
    };
    let policies = vec![
        NamedPolicy { name: "greedy".into(), factory: Box::new(|| Baseline::Greedy.build()) },
        planner("still", Motion::Still),
        planner("damped 0.5", Motion::Damped(0.5)),
        planner("damped 0.8", Motion::Damped(0.8)),
        planner("damped 0.9", Motion::Damped(0.9)),
        planner("constant", Motion::Constant),
        NamedPolicy {
            name: "oracle, present objects only".into(),
            factory: Box::new(|| Box::new(Oracle::with_foresight(Foresight::PresentObjects))),
        },
        NamedPolicy { name: Oracle::LABEL.into(), factory: Box::new(|| Box::new(Oracle::default())) },
    ];
    let mut summaries = evaluate(&scenario, &policies, &seeds, None).expect("no trace to write");
    pair_with(&mut summaries, "greedy").expect("greedy was run");
    print!("{}", format_table(&summaries));
}
