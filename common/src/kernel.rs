//! g's three layers (60→128→256→256, ReLU) as fused CPU kernels on reusable buffers, for acting and A3C updates.
//!
//! g is where the compute is: it runs on every relation row, f and the heads once per segment. Through burn each
//! layer is a product, a bias pass and a ReLU pass, each into a fresh buffer, and an update re-ran g under
//! autodiff on rows that acting had already pushed through it. Here each layer is one `gemm` call, then one
//! pass that adds the bias and applies the ReLU in place; buffers are kept and reused, so steady acting allocates
//! nothing; and [`backward`] takes g's gradient from the activations acting kept, written out:
//! per layer `dZ = dA ⊙ [A > 0]`, `dW += Xᵀ·dZ`, `db += Σ dZ`, `dX = dZ·Wᵀ`, with the segment sum's backward
//! handing each row its segment's gradient. Tests check both against burn (forward and autodiff).
//!
//! Weights use burn's layout, `[d_input, d_output]` row-major, as in the flat parameter vector.

use crate::model::{LAYERS, RELATION_FEATURES, RELATION_PARAMETER_COUNT};
use crate::observe::RELATION_DIM;

/// Width of g's first hidden layer.
const HIDDEN1: usize = LAYERS[0].2;
/// Width of g's second hidden layer.
const HIDDEN2: usize = LAYERS[1].2;

/// g's weights and biases, copied out of a flat parameter vector.
#[derive(Debug, Clone)]
pub struct RelationWeights {
    flat: Vec<f32>,
}

/// Offsets of (weight, bias) of layer `i` of g in the flat vector.
const fn offsets(layer: usize) -> (usize, usize) {
    let mut offset = 0;
    let mut i = 0;
    while i < layer {
        offset += LAYERS[i].1 * LAYERS[i].2 + LAYERS[i].2;
        i += 1;
    }
    (offset, offset + LAYERS[layer].1 * LAYERS[layer].2)
}

impl RelationWeights {
    /// g's part (the first [`RELATION_PARAMETER_COUNT`] values) of a full flat parameter vector.
    pub fn from_flat(flat: &[f32]) -> Self {
        assert!(flat.len() >= RELATION_PARAMETER_COUNT, "a flat vector holds g's parameters first");
        Self { flat: flat[..RELATION_PARAMETER_COUNT].to_vec() }
    }

    fn weight(&self, layer: usize) -> &[f32] {
        let (w, b) = offsets(layer);
        &self.flat[w..b]
    }

    fn bias(&self, layer: usize) -> &[f32] {
        let (_, b) = offsets(layer);
        &self.flat[b..b + LAYERS[layer].2]
    }
}

/// g's layer outputs (after ReLU) for a batch of rows. Buffers only grow: reuse one for each batch.
#[derive(Debug, Clone, Default)]
pub struct RelationActivations {
    rows: usize,
    hidden1: Vec<f32>,
    hidden2: Vec<f32>,
    relations: Vec<f32>,
}

impl RelationActivations {
    /// Rows computed.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// g's output, `[rows × 256]` row-major.
    pub fn relations(&self) -> &[f32] {
        &self.relations[..self.rows * RELATION_FEATURES]
    }

    /// Marks in `live` each of g's output units that is positive on at least one row.
    pub fn mark_live_units(&self, live: &mut [bool; RELATION_FEATURES]) {
        for row in self.relations().chunks_exact(RELATION_FEATURES) {
            for (flag, &value) in live.iter_mut().zip(row) {
                *flag |= value > 0.0;
            }
        }
    }
}

/// Scratch of [`backward`], kept between calls.
#[derive(Debug, Clone, Default)]
pub struct BackwardScratch {
    d_relations: Vec<f32>,
    d_hidden2: Vec<f32>,
    d_hidden1: Vec<f32>,
}

/// A row-major matrix operand: values, row stride, column stride.
#[derive(Clone, Copy)]
struct Operand<'a> {
    values: &'a [f32],
    row_stride: usize,
    column_stride: usize,
}

impl<'a> Operand<'a> {
    fn rows(values: &'a [f32], columns: usize) -> Self {
        Self { values, row_stride: columns, column_stride: 1 }
    }

    /// The transpose of a row-major `[_, columns]` matrix.
    fn transposed(values: &'a [f32], columns: usize) -> Self {
        Self { values, row_stride: 1, column_stride: columns }
    }

    fn check(&self, rows: usize, columns: usize, what: &str) {
        let last = (rows - 1) * self.row_stride + (columns - 1) * self.column_stride;
        assert!(last < self.values.len(), "{what}: [{rows} × {columns}] does not fit {} values", self.values.len());
    }
}

/// `dst[m × n] (+)= lhs[m × k] · rhs[k × n]`, single-threaded; `dst` row-major and contiguous.
#[allow(unsafe_code)]
fn matmul(m: usize, n: usize, k: usize, dst: &mut [f32], accumulate: bool, lhs: Operand<'_>, rhs: Operand<'_>) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    assert!(dst.len() >= m * n, "destination [{m} × {n}] does not fit {} values", dst.len());
    lhs.check(m, k, "left operand");
    rhs.check(k, n, "right operand");
    let stride = |s: usize| isize::try_from(s).expect("strides fit isize");
    // SAFETY: every index the product touches is inside its slice (checked above: the last element of each
    // operand lies within it, and strides are non-negative); `dst` is borrowed mutably, the operands shared, so
    // they do not overlap.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            stride(n),
            accumulate,
            lhs.values.as_ptr(),
            stride(lhs.column_stride),
            stride(lhs.row_stride),
            rhs.values.as_ptr(),
            stride(rhs.column_stride),
            stride(rhs.row_stride),
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Rows pushed through all three layers at a time, so that a block's activations stay in the core's cache
/// between layers and between a product and its bias-and-ReLU pass (512 × 256 values is 512 KiB).
const BLOCK_ROWS: usize = 512;

/// One layer on a block of rows: `output = ReLU(input · W + b)`, `output` holding `rows × d_out` values.
fn dense_relu(weights: &RelationWeights, layer: usize, input: &[f32], rows: usize, output: &mut [f32]) {
    let (_, d_in, d_out) = LAYERS[layer];
    matmul(rows, d_out, d_in, output, false, Operand::rows(input, d_in), Operand::rows(weights.weight(layer), d_out));
    let bias = weights.bias(layer);
    for row in output[..rows * d_out].chunks_exact_mut(d_out) {
        for (value, &b) in row.iter_mut().zip(bias) {
            *value = (*value + b).max(0.0);
        }
    }
}

/// g over `rows` relation rows (`features` row-major, 60 values a row) into `activations`.
pub fn forward(weights: &RelationWeights, features: &[f32], activations: &mut RelationActivations) {
    assert_eq!(features.len() % RELATION_DIM, 0, "features hold 60 values a row");
    let rows = features.len() / RELATION_DIM;
    activations.rows = rows;
    activations.hidden1.resize(rows * HIDDEN1, 0.0);
    activations.hidden2.resize(rows * HIDDEN2, 0.0);
    activations.relations.resize(rows * RELATION_FEATURES, 0.0);
    for start in (0..rows).step_by(BLOCK_ROWS) {
        let n = BLOCK_ROWS.min(rows - start);
        let hidden1 = &mut activations.hidden1[start * HIDDEN1..(start + n) * HIDDEN1];
        dense_relu(weights, 0, &features[start * RELATION_DIM..(start + n) * RELATION_DIM], n, hidden1);
        let hidden2 = &mut activations.hidden2[start * HIDDEN2..(start + n) * HIDDEN2];
        dense_relu(weights, 1, hidden1, n, hidden2);
        let relations = &mut activations.relations[start * RELATION_FEATURES..(start + n) * RELATION_FEATURES];
        dense_relu(weights, 2, hidden2, n, relations);
    }
}

/// g over `rows` relation rows and each row's relations added onto its segment's sum (`summed`,
/// `[segments × 256]`), keeping only one block's activations in `scratch`: for passes whose activations are not
/// needed later, which then never write them out of the cache.
pub fn forward_sums(
    weights: &RelationWeights,
    features: &[f32],
    row_segments: &[u32],
    summed: &mut [f32],
    scratch: &mut RelationActivations,
) {
    assert_eq!(features.len(), row_segments.len() * RELATION_DIM, "60 values and a segment per row");
    let rows = row_segments.len();
    for start in (0..rows).step_by(BLOCK_ROWS) {
        let n = BLOCK_ROWS.min(rows - start);
        forward(weights, &features[start * RELATION_DIM..(start + n) * RELATION_DIM], scratch);
        add_segment_sums(scratch, &row_segments[start..start + n], summed);
    }
}

/// Adds each row's relations onto its segment's sum; `summed` is `[segments × 256]`.
pub fn add_segment_sums(activations: &RelationActivations, row_segments: &[u32], summed: &mut [f32]) {
    assert_eq!(row_segments.len(), activations.rows, "a segment per row");
    for (row, &segment) in activations.relations().chunks_exact(RELATION_FEATURES).zip(row_segments) {
        let start = segment as usize * RELATION_FEATURES;
        for (sum, &value) in summed[start..start + RELATION_FEATURES].iter_mut().zip(row) {
            *sum += value;
        }
    }
}

/// `d = d ⊙ [activation > 0]`, written as a select so that it vectorises.
fn mask_by_relu(d: &mut [f32], activations: &[f32]) {
    for (d, &a) in d.iter_mut().zip(activations) {
        *d = if a > 0.0 { *d } else { 0.0 };
    }
}

/// `bias_gradient += Σ_rows d`.
fn add_column_sums(d: &[f32], columns: usize, bias_gradient: &mut [f32]) {
    for row in d.chunks_exact(columns) {
        for (sum, &value) in bias_gradient.iter_mut().zip(row) {
            *sum += value;
        }
    }
}

/// Adds to `gradient` (g's flat parameters, [`RELATION_PARAMETER_COUNT`] values) the gradient of a loss whose
/// gradient with respect to the segment sums is `d_summed` (`[segments × 256]`), for the rows `features` that
/// `activations` were computed from with `weights`.
pub fn backward(
    weights: &RelationWeights,
    features: &[f32],
    row_segments: &[u32],
    activations: &RelationActivations,
    d_summed: &[f32],
    gradient: &mut [f32],
    scratch: &mut BackwardScratch,
) {
    let rows = activations.rows;
    assert_eq!(features.len(), rows * RELATION_DIM, "the rows the activations came from");
    assert_eq!(row_segments.len(), rows, "a segment per row");
    assert_eq!(gradient.len(), RELATION_PARAMETER_COUNT, "g's parameters");
    if rows == 0 {
        return;
    }
    let BackwardScratch { d_relations, d_hidden2, d_hidden1 } = scratch;
    d_relations.resize(BLOCK_ROWS.min(rows) * RELATION_FEATURES, 0.0);
    d_hidden2.resize(BLOCK_ROWS.min(rows) * HIDDEN2, 0.0);
    d_hidden1.resize(BLOCK_ROWS.min(rows) * HIDDEN1, 0.0);
    // Block by block, as the forward pass, so that a block's gradients stay in cache through the three layers.
    for start in (0..rows).step_by(BLOCK_ROWS) {
        let n = BLOCK_ROWS.min(rows - start);
        fn block(values: &[f32], width: usize, start: usize, n: usize) -> &[f32] {
            &values[start * width..(start + n) * width]
        }
        let d_relations = &mut d_relations[..n * RELATION_FEATURES];
        let d_hidden2 = &mut d_hidden2[..n * HIDDEN2];
        let d_hidden1 = &mut d_hidden1[..n * HIDDEN1];
        let relations = block(activations.relations(), RELATION_FEATURES, start, n);
        let hidden2 = block(&activations.hidden2, HIDDEN2, start, n);
        let hidden1 = block(&activations.hidden1, HIDDEN1, start, n);
        let segments = &row_segments[start..start + n];
        let rows = d_relations.chunks_exact_mut(RELATION_FEATURES).zip(relations.chunks_exact(RELATION_FEATURES));
        for ((d_row, row), &segment) in rows.zip(segments) {
            let first = segment as usize * RELATION_FEATURES;
            for ((d, &a), &g) in d_row.iter_mut().zip(row).zip(&d_summed[first..first + RELATION_FEATURES]) {
                *d = if a > 0.0 { g } else { 0.0 };
            }
        }
        add_layer_gradient(gradient, 2, hidden2, n, d_relations);
        let w3 = Operand::transposed(weights.weight(2), RELATION_FEATURES);
        matmul(n, HIDDEN2, RELATION_FEATURES, d_hidden2, false, Operand::rows(d_relations, RELATION_FEATURES), w3);
        mask_by_relu(d_hidden2, hidden2);
        add_layer_gradient(gradient, 1, hidden1, n, d_hidden2);
        let w2 = Operand::transposed(weights.weight(1), HIDDEN2);
        matmul(n, HIDDEN1, HIDDEN2, d_hidden1, false, Operand::rows(d_hidden2, HIDDEN2), w2);
        mask_by_relu(d_hidden1, hidden1);
        add_layer_gradient(gradient, 0, block(features, RELATION_DIM, start, n), n, d_hidden1);
    }
}

/// `dW += Xᵀ·dZ` and `db += Σ dZ` of layer `layer` for `rows` rows.
fn add_layer_gradient(gradient: &mut [f32], layer: usize, input: &[f32], rows: usize, d_z: &[f32]) {
    let (_, d_in, d_out) = LAYERS[layer];
    let (w, b) = offsets(layer);
    let (weight_gradient, rest) = gradient[w..].split_at_mut(b - w);
    matmul(d_in, d_out, rows, weight_gradient, true, Operand::transposed(input, d_in), Operand::rows(d_z, d_out));
    add_column_sums(d_z, d_out, &mut rest[..d_out]);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{RelationInput, RelationalNet};
    use burn::tensor::{Device, Tensor, TensorData};
    use rand::{RngExt, SeedableRng};

    const SEGMENTS: usize = 4;

    /// Random rows in [-1, 1] and a segment per row, segment 2 of 4 left empty.
    fn random_rows(rows: usize, seed: u64) -> (Vec<f32>, Vec<u32>) {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        let features = (0..rows * RELATION_DIM).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let segments = (0..rows).map(|_| [0u32, 1, 3][rng.random_range(0..3usize)]).collect();
        (features, segments)
    }

    fn largest_difference(expected: &[f32], got: &[f32]) -> (f32, f32) {
        assert_eq!(expected.len(), got.len());
        let scale = expected.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let worst = expected.iter().zip(got).map(|(e, g)| (e - g).abs()).fold(0.0f32, f32::max);
        (worst, scale)
    }

    #[test]
    fn forward_matches_burn() {
        let device = Device::flex();
        let model = RelationalNet::new(&device);
        let weights = RelationWeights::from_flat(&model.to_flat());
        let (features, segments) = random_rows(53, 3);
        let output = model.forward(&RelationInput::new(&features, &segments, SEGMENTS, &device));
        let mut activations = RelationActivations::default();
        forward(&weights, &features, &mut activations);
        let mut summed = vec![0.0; SEGMENTS * RELATION_FEATURES];
        add_segment_sums(&activations, &segments, &mut summed);
        for (expected, got) in [
            (output.relations.try_into_vec_as::<f32>().unwrap(), activations.relations().to_vec()),
            (output.summed.try_into_vec_as::<f32>().unwrap(), summed),
        ] {
            let (worst, scale) = largest_difference(&expected, &got);
            assert!(scale > 0.0 && worst <= 1e-5 * scale, "largest difference {worst} against {scale}");
        }
    }

    #[test]
    fn backward_matches_autodiff() {
        let autodiff = Device::flex().autodiff();
        let model = RelationalNet::new(&autodiff);
        let weights = RelationWeights::from_flat(&model.to_flat());
        // A small batch, and one of several blocks with a partial last one.
        let batches = [random_rows(37, 1), random_rows(2 * BLOCK_ROWS + 23, 2)];
        let d_summed: Vec<f32> =
            (0..SEGMENTS * RELATION_FEATURES).map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0).collect();

        // Reference: loss = Σ_batches Σ d_summed ⊙ summed, differentiated by burn.
        let weight =
            Tensor::<2>::from_data(TensorData::new(d_summed.clone(), [SEGMENTS, RELATION_FEATURES]), &autodiff);
        let mut loss = None;
        for (features, segments) in &batches {
            let output = model.forward(&RelationInput::new(features, segments, SEGMENTS, &autodiff));
            let term = (output.summed * weight.clone()).sum();
            loss = Some(match loss {
                None => term,
                Some(total) => total + term,
            });
        }
        let expected = model.flat_gradients(&loss.unwrap().backward())[..RELATION_PARAMETER_COUNT].to_vec();

        let mut gradient = vec![0.0; RELATION_PARAMETER_COUNT];
        let mut scratch = BackwardScratch::default();
        let mut activations = RelationActivations::default();
        for (features, segments) in &batches {
            forward(&weights, features, &mut activations);
            backward(&weights, features, segments, &activations, &d_summed, &mut gradient, &mut scratch);
        }
        let (worst, scale) = largest_difference(&expected, &gradient);
        assert!(scale > 0.0 && worst <= 1e-5 * scale, "largest difference {worst} against largest gradient {scale}");
        let mut offset = 0;
        for &(name, d_in, d_out) in &LAYERS[..3] {
            for (part, n) in [("weight", d_in * d_out), ("bias", d_out)] {
                assert!(gradient[offset..offset + n].iter().any(|g| *g != 0.0), "{name}.{part} got no gradient");
                offset += n;
            }
        }
    }

    #[test]
    fn sums_without_kept_activations_match_the_kept_pass() {
        let weights = RelationWeights::from_flat(&RelationalNet::new(&Device::flex()).to_flat());
        // More rows than a block, so that the sums run over several blocks.
        let (features, segments) = random_rows(2 * BLOCK_ROWS + 77, 5);
        let mut activations = RelationActivations::default();
        forward(&weights, &features, &mut activations);
        let mut expected = vec![0.0; SEGMENTS * RELATION_FEATURES];
        add_segment_sums(&activations, &segments, &mut expected);
        let mut got = vec![0.0; SEGMENTS * RELATION_FEATURES];
        forward_sums(&weights, &features, &segments, &mut got, &mut RelationActivations::default());
        let (worst, scale) = largest_difference(&expected, &got);
        assert!(scale > 0.0 && worst <= 1e-5 * scale, "largest difference {worst} against {scale}");
    }

    #[test]
    fn an_empty_batch_adds_nothing() {
        let weights = RelationWeights::from_flat(&RelationalNet::new(&Device::flex()).to_flat());
        let mut activations = RelationActivations::default();
        forward(&weights, &[], &mut activations);
        assert_eq!(activations.rows(), 0);
        let mut gradient = vec![0.0; RELATION_PARAMETER_COUNT];
        backward(&weights, &[], &[], &activations, &[], &mut gradient, &mut BackwardScratch::default());
        assert!(gradient.iter().all(|g| *g == 0.0));
    }
}
