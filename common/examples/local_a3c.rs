//! Single-process A3C loop for quick experiments: one worker, the optimizer applied in place, no network.
//! `cargo run --release -p vsn-common --example local_a3c -- SECONDS [KEY=VALUE ...]` with training keys
//! (lr, entropy_beta, t_max, envs_per_actor, train_all_sensors, optimizer, max_grad_norm, value_coef, gamma,
//! imitation_updates, batch_lr_scaling, …). `BATCH=n` in the environment averages n rollouts (each clipped, all from
//! the same weights) into one step as the learner aggregates pushes (`lr_for_batch`, `apply_mean`): the batch
//! rule without processes. `STALENESS=s` computes every rollout from the weights of s updates before (as N actors
//! with one push in flight and batches of B see about 2N/B − 1). `GRADIENTS=n` stops after n rollouts instead of
//! SECONDS.

use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use vsn_common::a3c::{A3cWorker, NetworkPolicy};
use vsn_common::config::TrainingConfig;
use vsn_common::eval::{NamedPolicy, evaluate, format_table};
use vsn_common::optim::{OptimizerState, clip_global_norm};
use vsn_common::policy::Baseline;
use vsn_common::{ScenarioConfig, model::PARAMETER_COUNT};

fn main() {
    let mut args = std::env::args().skip(1);
    let seconds: f64 = args.next().map_or(60.0, |s| s.parse().unwrap());
    let mut text = String::new();
    for kv in args {
        let (k, v) = kv.split_once('=').unwrap();
        let quoted =
            if v.parse::<f64>().is_ok() || v == "true" || v == "false" { v.to_owned() } else { format!("{v:?}") };
        text.push_str(&format!("{k} = {quoted}\n"));
    }
    let training: TrainingConfig = toml::from_str(&text).unwrap();
    let scenario = match std::env::var("SCENARIO") {
        Ok(path) => ScenarioConfig::from_file(std::path::Path::new(&path)).unwrap(),
        Err(_) => ScenarioConfig::default(),
    };
    let mut worker = A3cWorker::new(scenario.clone(), training.clone(), 7);
    let mut params = worker.weights();
    let mut optimizer = OptimizerState::new(training.optimizer, PARAMETER_COUNT);
    let batch: usize = std::env::var("BATCH").map_or(1, |b| b.parse().expect("BATCH is a count"));
    let budget: u64 = std::env::var("GRADIENTS").map_or(u64::MAX, |g| g.parse().expect("GRADIENTS is a count"));
    let lag: usize = std::env::var("STALENESS").map_or(0, |s| s.parse().expect("STALENESS is a count"));
    let mut history = std::collections::VecDeque::from([params.clone()]);
    let start = Instant::now();
    let (mut updates, mut steps, mut episodes, mut captured, mut appeared) = (0u64, 0u64, 0u64, 0u64, 0u64);
    let mut last_print = 0.0;
    let mut mean = vec![0.0f32; PARAMETER_COUNT];
    let mut squares = vec![0.0f32; PARAMETER_COUNT];
    // The gradient noise scale (McCandlish et al. 2018), from each batch: the single gradients' mean squared norm
    // S and the batch mean's squared norm M give |G|² = (B·M − S)/(B − 1) and tr Σ = B·(S − M)/(B − 1), averaged
    // over a print interval; B_noise = tr Σ / |G|².
    let (mut noise_trace, mut noise_signal) = (0.0f64, 0.0f64);
    while start.elapsed().as_secs_f64() < seconds && updates < budget {
        let mut result = worker.rollout_for(updates as f64);
        let mut norm = clip_global_norm(&mut result.gradient, training.max_grad_norm);
        let mut single_squares = vsn_common::optim::clipped_norm(norm, training.max_grad_norm).powi(2);
        mean.copy_from_slice(&result.gradient);
        squares.iter_mut().zip(&result.gradient).for_each(|(q, g)| *q = g * g);
        for _ in 1..batch {
            let mut more = worker.rollout_for(updates as f64);
            norm = clip_global_norm(&mut more.gradient, training.max_grad_norm);
            single_squares += vsn_common::optim::clipped_norm(norm, training.max_grad_norm).powi(2);
            mean.iter_mut().zip(&more.gradient).for_each(|(m, g)| *m += g);
            squares.iter_mut().zip(&more.gradient).for_each(|(q, g)| *q += g * g);
            result.stats.agent_steps += more.stats.agent_steps;
            result.stats.episodes += more.stats.episodes;
            result.stats.captured += more.stats.captured;
            result.stats.appeared += more.stats.appeared;
        }
        mean.iter_mut().for_each(|m| *m /= batch as f32);
        squares.iter_mut().for_each(|q| *q /= batch as f32);
        if batch > 1 {
            let b = batch as f64;
            let (s, m) = (single_squares / b, vsn_common::optim::global_norm(&mean).powi(2));
            noise_signal += (b * m - s) / (b - 1.0);
            noise_trace += b * (s - m) / (b - 1.0);
        }
        let lr = training.lr_for_batch(updates as f64, batch);
        let single = training.batch_lr_scaling.single_gradient_statistics().then_some(squares.as_slice());
        optimizer.apply_mean(&training, lr, &mut params, &mean, single, batch as u64);
        history.push_back(params.clone());
        if history.len() > lag + 1 {
            history.pop_front();
        }
        worker.set_weights(&history[0]).unwrap();
        updates += batch as u64;
        steps += result.stats.agent_steps;
        episodes += result.stats.episodes;
        captured += result.stats.captured;
        appeared += result.stats.appeared;
        let t = start.elapsed().as_secs_f64();
        if t - last_print > 10.0 {
            last_print = t;
            let s = result.stats;
            println!(
                "t={t:.0}s updates={updates} steps/s={:.0} capture={:.1}% ent={:.3} |g|={norm:.2} live={:.2} sum={:.1} vloss={:.3} B_noise={:.2}",
                steps as f64 / t,
                100.0 * captured as f64 / appeared.max(1) as f64,
                s.entropy,
                s.live_g_fraction,
                s.summed_feature_norm,
                s.value_loss,
                noise_trace / noise_signal
            );
            (captured, appeared) = (0, 0);
            (noise_trace, noise_signal) = (0.0, 0.0);
        }
    }
    println!("episodes {episodes}");
    let weights = params.clone();
    let w2 = params.clone();
    let mut policies: Vec<NamedPolicy> = vec![
        NamedPolicy {
            name: "rl-deterministic".into(),
            factory: Box::new(move || Box::new(NetworkPolicy::new(&weights, true).unwrap())),
        },
        NamedPolicy {
            name: "rl-stochastic".into(),
            factory: Box::new(move || Box::new(NetworkPolicy::new(&w2, false).unwrap())),
        },
    ];
    for b in [Baseline::Random, Baseline::LawnMower] {
        policies.push(NamedPolicy { name: b.name().into(), factory: Box::new(move || b.build()) });
    }
    let seeds: Vec<u64> = (1..=100).collect();
    print!("{}", format_table(&evaluate(&scenario, &policies, &seeds, None).unwrap()));
}
