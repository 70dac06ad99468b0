//! Simulator and encoder speed, and their cost beside the relation network they feed.
//!
//! - `sim/ticks_5x50`: simulation ticks/s on a fixed 5-sensor, 50-object scene.
//! - `encode/relations_5x50`: relation rows encoded/s for that scene, every sensor controlled.
//! - `ratio/agent_step_and_encode_5x50` beside `ratio/g_network_standin_5x50`: one agent step (3 ticks, the
//!   default range's slowest time scale) plus its encoding, against one inference pass of g (60→128→256→256 with
//!   ReLU) over the same rows as plain f32 matrix products from the `gemm` crate that burn's CPU backend uses.
//!   The target is under 5%.

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use vsn_common::config::Span;
use vsn_common::observe::{ObservationHistory, RELATION_DIM, RelationBatch};
use vsn_common::{Action, Episode, ScenarioConfig};

fn scene_5x50(ticks_per_step: u32) -> ScenarioConfig {
    let mut config = ScenarioConfig::default();
    config.sensors.count = Span::fixed(5);
    config.objects.count = Span::fixed(50);
    config.objects.initial_fraction = Span::fixed(1.0);
    config.episode.agent_steps = Span::fixed(1_000_000);
    config.episode.ticks_per_step = Span::fixed(ticks_per_step);
    config
}

fn ticks(c: &mut Criterion) {
    let config = scene_5x50(1);
    const STEPS: u64 = 200;
    let mut group = c.benchmark_group("sim");
    group.throughput(Throughput::Elements(STEPS));
    group.bench_function("ticks_5x50", |b| {
        let actions = [Action::Stay; 5];
        b.iter_batched_ref(
            || Episode::new(&config, 11),
            |episode| {
                for _ in 0..STEPS {
                    episode.step(&actions);
                }
            },
            BatchSize::SmallInput,
        );
    });
    group.finish();
}

fn encode(c: &mut Criterion) {
    let episode = Episode::new(&scene_5x50(1), 11);
    let history = ObservationHistory::new(&episode);
    let mut batch = RelationBatch::new();
    batch.push_environment(&episode, &history, 0..5);
    let mut group = c.benchmark_group("encode");
    group.throughput(Throughput::Elements(batch.rows() as u64));
    group.bench_function("relations_5x50", |b| {
        b.iter(|| {
            batch.clear();
            batch.push_environment(&episode, &history, 0..5);
            batch.rows()
        });
    });
    group.finish();
}

/// `out[m × n] = relu(a[m × k] · b[k × n])`, row-major, single-threaded.
#[allow(unsafe_code)] // gemm's entry point takes raw strided pointers.
fn matmul_relu(a: &[f32], b: &[f32], out: &mut [f32], m: usize, k: usize, n: usize) {
    assert!(a.len() == m * k && b.len() == k * n && out.len() == m * n);
    // SAFETY: the slices are as long as the row-major shapes passed, with the strides given, and do not overlap.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            n as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    for x in out.iter_mut() {
        *x = x.max(0.0);
    }
}

fn ratio(c: &mut Criterion) {
    let config = scene_5x50(3);
    let mut episode = Episode::new(&config, 11);
    let mut history = ObservationHistory::new(&episode);
    let mut batch = RelationBatch::new();
    // Warm the state up a little so that histories differ and a few objects are captured.
    for _ in 0..4 {
        episode.step(&[Action::Right; 5]);
        history.record(&episode);
    }
    batch.push_environment(&episode, &history, 0..5);
    let rows = batch.rows();

    let mut group = c.benchmark_group("ratio");
    group.bench_function("agent_step_and_encode_5x50", |b| {
        let actions = [Action::Up, Action::Down, Action::Left, Action::Right, Action::Stay];
        b.iter_batched_ref(
            || (episode.clone(), history.clone()),
            |(episode, history)| {
                episode.step(&actions);
                history.record(episode);
                batch.clear();
                batch.push_environment(episode, history, 0..5);
                batch.rows()
            },
            BatchSize::SmallInput,
        );
    });

    let inputs: Vec<f32> = (0..rows * RELATION_DIM).map(|i| (i % 17) as f32 * 0.05 - 0.4).collect();
    let weights =
        |k: usize, n: usize| -> Vec<f32> { (0..k * n).map(|i| ((i * 7919) % 101) as f32 * 1e-3 - 0.05).collect() };
    let (w1, w2, w3) = (weights(RELATION_DIM, 128), weights(128, 256), weights(256, 256));
    let (mut h1, mut h2, mut h3) = (vec![0.0; rows * 128], vec![0.0; rows * 256], vec![0.0; rows * 256]);
    group.bench_function("g_network_standin_5x50", |b| {
        b.iter(|| {
            matmul_relu(&inputs, &w1, &mut h1, rows, RELATION_DIM, 128);
            matmul_relu(&h1, &w2, &mut h2, rows, 128, 256);
            matmul_relu(&h2, &w3, &mut h3, rows, 256, 256);
            h3[0]
        });
    });
    group.finish();
    eprintln!("ratio bench: {rows} relation rows per agent step");
}

criterion_group!(benches, ticks, encode, ratio);
criterion_main!(benches);
