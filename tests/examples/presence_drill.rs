//! The presence drill of issue 33, on the default scenario: `learner serve` and ACTORS real `actor --envs 2`
//! processes, then another client (127.0.0.2) beside them holding 5 and then 200 idle presence streams, 8
//! observers' full streams, and pushing zero gradients from a new id each push (FLOOD pushes a second); the
//! real actors' gradients used a second over SECONDS each, with a phase alone before and after each, since the
//! rate climbs for minutes as the policy learns (captured objects leave the observation): each phase is compared
//! with the mean of its two neighbours alone. The batch rule's inputs (`actors_pushing`, `batch_target`) at the
//! end of each.
//!
//! `cargo build --release --workspace --all-targets && target/release/examples/presence_drill [SECONDS] [ACTORS]
//! [FLOOD]`

use std::time::Duration;

use vsn_tests::hostile::{Behaviour, Hostile};
use vsn_tests::{LearnerProcess, start_actor, wait_until};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let seconds: f64 = args.first().map_or(15.0, |s| s.parse().expect("SECONDS"));
    let actors: usize = args.get(1).map_or(4, |s| s.parse().expect("ACTORS"));
    let flood: f64 = args.get(2).map_or(50.0, |s| s.parse().expect("FLOOD"));
    let dir = tempfile::tempdir().expect("a temporary run dir");
    let learner = LearnerProcess::start(dir.path(), &["--no-tensorboard"]);
    let mut children: Vec<_> =
        (0..actors).map(|n| start_actor(&learner.uri(), &["--id", &format!("real-{n}"), "--envs", "2"])).collect();
    learner.wait_for("the actors pushing", Duration::from_secs(120), |s| s.actors_pushing as usize == actors);
    // A warm-up past the first and slowest rollouts.
    std::thread::sleep(Duration::from_secs_f64(2.0 * seconds));
    let other: std::net::IpAddr = "127.0.0.2".parse().expect("an address");
    let phase = |_name: &str, hostile: Option<&Hostile>| {
        let (before, flood_before) = (learner.status(), hostile.map_or(0, Hostile::used));
        std::thread::sleep(Duration::from_secs_f64(seconds));
        let (after, flood_after) = (learner.status(), hostile.map_or(0, Hostile::used));
        let real = (after.pushes_applied - before.pushes_applied) - (flood_after - flood_before);
        (real as f64 / seconds, after, flood_after - flood_before)
    };
    println!(
        "| beside the actors | real actors' gradients used/s | alone before and after | ratio | actors_pushing | batch_target | flood's used |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    let mut before = phase("nothing", None).0;
    let mut worst = f64::INFINITY;
    for (name, behaviour) in [
        ("5 idle presence streams", Behaviour::IdlePresence(5)),
        ("200 idle presence streams", Behaviour::IdlePresence(200)),
        ("8 observers' full streams", Behaviour::Observers(8)),
        ("zero gradients from rotating ids", Behaviour::ZeroFlood(flood)),
    ] {
        let hostile = Hostile::start(&learner.uri(), other, behaviour);
        if let Behaviour::IdlePresence(n) | Behaviour::Observers(n) = behaviour {
            wait_until("the streams open", Duration::from_secs(60), || hostile.streams_open() == n as u64);
        }
        let (rate, status, flood_used) = phase(name, Some(&hostile));
        hostile.stop();
        std::thread::sleep(Duration::from_millis(500));
        let after = phase("nothing", None).0;
        let alone = (before + after) / 2.0;
        worst = worst.min(rate / alone);
        println!(
            "| {name} | {rate:.1} | {before:.1} and {after:.1} | {:.3} | {} | {} | {flood_used} |",
            rate / alone,
            status.actors_pushing,
            status.batch_target
        );
        before = after;
    }
    println!("lowest ratio {worst:.3}");
    for child in &mut children {
        let _ = child.kill();
        let _ = child.wait();
    }
}
