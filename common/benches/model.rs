//! The relational network's compute on burn-flex, set against the machine's fp32 matrix-product rate.
//!
//! - `model/inference_5x50`: one inference pass (no autodiff) over the 2,600 relation rows of a 5-sensor,
//!   50-object scene with every sensor controlled.
//! - `model/train_step_8x20`: forward and backward of one A3C update on the stored rows of 8 environments × 20
//!   steps of main-agent transitions on the default scenario (about 100 rows a transition).
//!
//! - `kernel/inference_5x50`: the A3C worker's pass over its trained segments: g through
//!   [`vsn_common::kernel`]'s fused layers on reused buffers with every activation kept (`kernel::forward`), the
//!   segment sums, f and the heads in burn. Acting-only passes and the evaluation use `kernel::forward_sums`,
//!   which keeps one block instead.
//! - `kernel/update_8x20`: the update as the A3C worker runs it on the same 160 transitions, kept as 20 steps of
//!   8 segments with g's activations from acting: f and the heads under burn's autodiff, then g's written-out
//!   backward; no second forward of g.
//!
//! FLOPs counted: 2 per multiply-add of g's three layers per row (g dominates; f and the heads are per segment),
//! 3× that for a training step (forward, and backward's two products per layer), 2× for the kernel update
//! (backward only).

use burn::tensor::{Device, Tensor, TensorData};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use vsn_common::config::Span;
use vsn_common::kernel::{self, BackwardScratch, RelationActivations, RelationWeights};
use vsn_common::model::{RELATION_FEATURES, RELATION_PARAMETER_COUNT, RelationInput, RelationalNet};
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

fn kernel_inference(c: &mut Criterion) {
    let device = Device::flex();
    let model = RelationalNet::new(&device);
    let weights = RelationWeights::from_flat(&model.to_flat());
    let batch = scene_batch(5, 50, 1);
    let mut activations = RelationActivations::default();
    let mut summed = Vec::new();
    let mut group = c.benchmark_group("kernel");
    group.throughput(Throughput::Elements(2 * G_MACS_PER_ROW * batch.rows() as u64));
    group.bench_function("inference_5x50", |b| {
        b.iter(|| {
            kernel::forward(&weights, batch.features(), &mut activations);
            summed.clear();
            summed.resize(batch.segments() * RELATION_FEATURES, 0.0);
            kernel::add_segment_sums(&activations, batch.row_segments(), &mut summed);
            let summed =
                Tensor::<2>::from_data(TensorData::new(summed.clone(), [batch.segments(), RELATION_FEATURES]), &device);
            model.heads(summed).0.try_into_vec_as::<f32>().unwrap()
        });
    });
    group.finish();
}

fn kernel_update(c: &mut Criterion) {
    let autodiff = Device::flex().autodiff();
    let model = RelationalNet::new(&autodiff);
    let weights = RelationWeights::from_flat(&model.to_flat());
    let mut config = ScenarioConfig::default();
    config.sensors.count = Span::fixed(3);
    config.objects.count = Span::fixed(25);
    config.objects.initial_fraction = Span::fixed(1.0);
    let mut rows = 0;
    let steps: Vec<_> = (0..20)
        .map(|step| {
            let mut batch = RelationBatch::new();
            for env in 0..8 {
                let episode = Episode::new(&config, step * 8 + env);
                let history = ObservationHistory::new(&episode);
                batch.push_environment(&episode, &history, [0]);
            }
            rows += batch.rows();
            let mut activations = RelationActivations::default();
            kernel::forward(&weights, batch.features(), &mut activations);
            let mut summed = vec![0.0; 8 * RELATION_FEATURES];
            kernel::add_segment_sums(&activations, batch.row_segments(), &mut summed);
            (batch, activations, summed)
        })
        .collect();
    let mut scratch = BackwardScratch::default();
    let mut group = c.benchmark_group("kernel");
    group.throughput(Throughput::Elements(2 * 2 * G_MACS_PER_ROW * rows as u64));
    group.bench_function("update_8x20", |b| {
        b.iter(|| {
            let summed: Vec<f32> = steps.iter().flat_map(|(_, _, s)| s.iter().copied()).collect();
            let summed =
                Tensor::<2>::from_data(TensorData::new(summed, [160, RELATION_FEATURES]), &autodiff).require_grad();
            let (logits, values) = model.heads(summed.clone());
            let gradients = (logits.sum() + values.sum()).backward();
            let mut flat = model.flat_gradients(&gradients);
            let d_summed = summed.grad(&gradients).expect("a leaf").try_into_vec_as::<f32>().unwrap();
            for (i, (batch, activations, _)) in steps.iter().enumerate() {
                let d_step = &d_summed[i * 8 * RELATION_FEATURES..(i + 1) * 8 * RELATION_FEATURES];
                let gradient = &mut flat[..RELATION_PARAMETER_COUNT];
                kernel::backward(
                    &weights,
                    batch.features(),
                    batch.row_segments(),
                    activations,
                    d_step,
                    gradient,
                    &mut scratch,
                );
            }
            flat.len()
        });
    });
    group.finish();
    eprintln!("kernel update rows: {rows}");
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = inference, train_step, kernel_inference, kernel_update
}
criterion_main!(benches);
