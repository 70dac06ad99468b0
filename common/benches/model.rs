//! The relational network's compute on burn-flex, set against the machine's fp32 matrix-product rate.
//!
//! - `model/inference_5x50`: one inference pass (no autodiff) over the 2,600 relation rows of a 5-sensor,
//!   50-object scene with every sensor controlled.
//! - `model/train_step_8x20`: forward and backward of one A3C update on the stored rows of 8 environments × 20
//!   steps of main-agent transitions on the default scenario (about 100 rows a transition).
//!
//! FLOPs counted: 2 per multiply-add of g's three layers per row (g dominates; f and the heads are per segment),
//! 3× that for a training step (forward, and backward's two products per layer).

use burn::tensor::Device;
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use vsn_common::config::Span;
use vsn_common::model::{RelationInput, RelationalNet};
use vsn_common::observe::{ObservationHistory, RelationBatch};
use vsn_common::{Episode, ScenarioConfig};

// As in the binaries: burn allocates and frees large buffers every pass.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const G_MACS_PER_ROW: u64 = 60 * 128 + 128 * 256 + 256 * 256;

fn scene_batch(sensors: u32, objects: u32, envs: u64) -> RelationBatch {
    let mut config = ScenarioConfig::default();
    config.sensors.count = Span::fixed(sensors);
    config.objects.count = Span::fixed(objects);
    config.objects.initial_fraction = Span::fixed(1.0);
    let mut batch = RelationBatch::new();
    for seed in 0..envs {
        let episode = Episode::new(&config, seed);
        let history = ObservationHistory::new(&episode);
        batch.push_environment(&episode, &history, 0..sensors as usize);
    }
    batch
}

fn inference(c: &mut Criterion) {
    let device = Device::flex();
    let model = RelationalNet::new(&device);
    let batch = scene_batch(5, 50, 1);
    let mut group = c.benchmark_group("model");
    group.throughput(Throughput::Elements(2 * G_MACS_PER_ROW * batch.rows() as u64));
    group.bench_function("inference_5x50", |b| {
        b.iter(|| {
            let input = RelationInput::from_batch(&batch, &device);
            model.forward(&input).logits.try_into_vec_as::<f32>().unwrap()
        });
    });
    group.finish();
}

fn train_step(c: &mut Criterion) {
    let device = Device::flex().autodiff();
    let model = RelationalNet::new(&device);
    // 160 transitions of one controlled sensor each, 3 sensors and 25 objects: the default scenario's middle.
    let mut batch = RelationBatch::new();
    let mut config = ScenarioConfig::default();
    config.sensors.count = Span::fixed(3);
    config.objects.count = Span::fixed(25);
    config.objects.initial_fraction = Span::fixed(1.0);
    for seed in 0..160 {
        let episode = Episode::new(&config, seed);
        let history = ObservationHistory::new(&episode);
        batch.push_environment(&episode, &history, [0]);
    }
    let mut group = c.benchmark_group("model");
    group.throughput(Throughput::Elements(3 * 2 * G_MACS_PER_ROW * batch.rows() as u64));
    group.bench_function("train_step_8x20", |b| {
        b.iter(|| {
            let input = RelationInput::from_batch(&batch, &device);
            let output = model.forward(&input);
            let loss = output.logits.sum() + output.values.sum();
            let gradients = loss.backward();
            model.flat_gradients(&gradients).len()
        });
    });
    group.finish();
    eprintln!("train_step rows: {}", batch.rows());
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = inference, train_step
}
criterion_main!(benches);
