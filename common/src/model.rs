//! The relational network policy of the paper's section 4.3, on burn's flex CPU backend.
//!
//! For each relation row (60 values): g = Linear 60→128 → ReLU → Linear 128→256 → ReLU → Linear 256→256 → ReLU.
//! The rows of each (environment, controlled sensor) segment are summed with one index-add, then
//! f = Linear 256→256 → ReLU → Dropout(0.02), and two heads: 5 action logits (softmax gives the probabilities) and
//! one value.
//!
//! Parameters move between processes as one flat f32 vector in a fixed order, [`LAYERS`] order with each layer's
//! weight (burn's `[d_input, d_output]` layout, row-major) before its bias. burn's parameter ids are random per
//! process, so they never leave it.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::nn::{Dropout, DropoutConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Gradients, IndexingUpdateOp, Int, Tensor, TensorData};
use thiserror::Error;

use crate::observe::RELATION_DIM;
use crate::sim::Action;

/// Width of g's output and of f.
pub const RELATION_FEATURES: usize = 256;
/// Dropout probability after f.
pub const DROPOUT: f64 = 0.02;

/// The layers in parameter order: name, inputs, outputs.
pub const LAYERS: [(&str, usize, usize); 6] = [
    ("g1", RELATION_DIM, 128),
    ("g2", 128, 256),
    ("g3", 256, RELATION_FEATURES),
    ("f", RELATION_FEATURES, 256),
    ("policy", 256, Action::COUNT),
    ("value", 256, 1),
];

/// The architecture as one line, part of the model fingerprint.
pub const ARCHITECTURE: &str = "rn-v1 g:60-128-256-256 f:256 dropout:0.02 heads:5+1 order:weight[in,out],bias";

/// Parameters in all: 173,958.
pub const PARAMETER_COUNT: usize = {
    let mut total = 0;
    let mut i = 0;
    while i < LAYERS.len() {
        total += LAYERS[i].1 * LAYERS[i].2 + LAYERS[i].2;
        i += 1;
    }
    total
};

/// Parameters of g (`g1` … `g3`), the head of the flat vector: 106,624.
pub const RELATION_PARAMETER_COUNT: usize = {
    let mut total = 0;
    let mut i = 0;
    while i < 3 {
        total += LAYERS[i].1 * LAYERS[i].2 + LAYERS[i].2;
        i += 1;
    }
    total
};

/// Every parameter tensor in order: its name (`g1.weight`, `g1.bias`, …) and shape.
pub fn parameter_layout() -> Vec<(String, Vec<usize>)> {
    LAYERS
        .iter()
        .flat_map(|&(name, d_in, d_out)| {
            [(format!("{name}.weight"), vec![d_in, d_out]), (format!("{name}.bias"), vec![d_out])]
        })
        .collect()
}

/// A flat vector that does not fit the model.
#[derive(Debug, Error, PartialEq, Eq)]
#[error("flat parameters have {got} values, the model has {expected}")]
pub struct LayoutMismatch {
    /// Values given.
    pub got: usize,
    /// Values the model holds.
    pub expected: usize,
}

/// The relational network of the paper's section 4.3: g over every relation row, summed per segment, then f
/// and the policy and value heads.
#[derive(Module, Debug)]
pub struct RelationalNet {
    g1: Linear,
    g2: Linear,
    g3: Linear,
    f: Linear,
    dropout: Dropout,
    policy: Linear,
    value: Linear,
}

/// What one forward pass computes, with the intermediate values that training logs as vital signs.
#[derive(Debug, Clone)]
pub struct ForwardOutput {
    /// Action logits, `[segments, 5]`.
    pub logits: Tensor<2>,
    /// Value estimates, `[segments]`.
    pub values: Tensor<1>,
    /// g's output per relation row, `[rows, 256]`.
    pub relations: Tensor<2>,
    /// The sum of each segment's relations, `[segments, 256]`.
    pub summed: Tensor<2>,
}

/// A batch of relation rows on a device, ready for [`RelationalNet::forward`].
#[derive(Debug, Clone)]
pub struct RelationInput {
    /// `[rows, 60]`; `None` when the batch has no rows.
    pub features: Option<Tensor<2>>,
    /// The segment of each row, `[rows]`.
    pub segments: Option<Tensor<1, Int>>,
    /// Segments, empty ones included.
    pub segment_count: usize,
}

impl RelationInput {
    /// Uploads rows (row-major, 60 values each) and their segment indices.
    pub fn new(features: &[f32], row_segments: &[u32], segment_count: usize, device: &Device) -> Self {
        let rows = row_segments.len();
        assert_eq!(features.len(), rows * RELATION_DIM, "features hold 60 values a row");
        if rows == 0 {
            return Self { features: None, segments: None, segment_count };
        }
        let features = Tensor::<2>::from_data(TensorData::new(features.to_vec(), [rows, RELATION_DIM]), device);
        let indices: Vec<i32> = row_segments.iter().map(|&s| s as i32).collect();
        let segments = Tensor::<1, Int>::from_data(TensorData::new(indices, [rows]), device);
        Self { features: Some(features), segments: Some(segments), segment_count }
    }

    /// The rows and segments of a [`crate::observe::RelationBatch`].
    pub fn from_batch(batch: &crate::observe::RelationBatch, device: &Device) -> Self {
        Self::new(batch.features(), batch.row_segments(), batch.segments(), device)
    }
}

impl RelationalNet {
    /// A freshly initialised network (burn's default Linear initialisation) on `device`.
    pub fn new(device: &Device) -> Self {
        let linear = |i: usize| LinearConfig::new(LAYERS[i].1, LAYERS[i].2).init(device);
        Self {
            g1: linear(0),
            g2: linear(1),
            g3: linear(2),
            f: linear(3),
            dropout: DropoutConfig::new(DROPOUT).init(),
            policy: linear(4),
            value: linear(5),
        }
    }

    /// One pass over every segment of the batch.
    pub fn forward(&self, input: &RelationInput) -> ForwardOutput {
        self.forward_scaled(input, None)
    }

    /// [`Self::forward`] with each row's relation vector (g's output) multiplied by `scale[row]` before the
    /// segment sums; the paper's section 5 takes the gradient with respect to this vector at 1.
    pub fn forward_scaled(&self, input: &RelationInput, scale: Option<Tensor<1>>) -> ForwardOutput {
        let (relations, summed) = self.relation_sums(input, scale);
        let (logits, values) = self.heads(summed.clone());
        ForwardOutput { logits, values, relations, summed }
    }

    /// g over every row and the (scaled) segment sums: `[rows, 256]` and `[segments, 256]`.
    pub(crate) fn relation_sums(&self, input: &RelationInput, scale: Option<Tensor<1>>) -> (Tensor<2>, Tensor<2>) {
        let device = self.g1.weight.device();
        match (&input.features, &input.segments) {
            (Some(features), Some(segments)) => {
                let h = relu(self.g1.forward(features.clone()));
                let h = relu(self.g2.forward(h));
                let relations = relu(self.g3.forward(h));
                let zeros = Tensor::<2>::zeros([input.segment_count, RELATION_FEATURES], &device);
                let scaled = match scale {
                    Some(scale) => relations.clone() * scale.unsqueeze_dim::<2>(1),
                    None => relations.clone(),
                };
                let summed = zeros.select_assign(0, segments.clone(), scaled, IndexingUpdateOp::Add);
                (relations, summed)
            }
            _ => (
                Tensor::<2>::zeros([0, RELATION_FEATURES], &device),
                Tensor::<2>::zeros([input.segment_count, RELATION_FEATURES], &device),
            ),
        }
    }

    /// f and the two heads on summed relation features `[segments, 256]`: the action logits `[segments, 5]` and
    /// the values `[segments]`.
    pub fn heads(&self, summed: Tensor<2>) -> (Tensor<2>, Tensor<1>) {
        self.heads_masked(summed, None)
    }

    /// [`Self::heads`] with f's output also multiplied by `mask` (`[segments, 256]`, a dropout mask drawn by the
    /// caller from a generator of its own, so that passes on several threads draw independently of each other
    /// and of their order), after the module's own dropout.
    pub fn heads_masked(&self, summed: Tensor<2>, mask: Option<Tensor<2>>) -> (Tensor<2>, Tensor<1>) {
        let mut hidden = self.dropout.forward(relu(self.f.forward(summed)));
        if let Some(mask) = mask {
            hidden = hidden * mask;
        }
        let logits = self.policy.forward(hidden.clone());
        let values = self.value.forward(hidden).squeeze_dim::<1>(1);
        (logits, values)
    }

    /// This network with another dropout probability on f's output (it acts only where autodiff is on: a
    /// [`Module::valid`] copy never drops).
    pub fn with_dropout(mut self, probability: f64) -> Self {
        self.dropout = DropoutConfig::new(probability).init();
        self
    }

    /// The parameters as one flat vector in the fixed order.
    pub fn to_flat(&self) -> Vec<f32> {
        let mut visitor = Flatten { out: Vec::with_capacity(PARAMETER_COUNT) };
        self.visit(&mut visitor);
        visitor.out
    }

    /// This network with its parameters replaced from a flat vector in the fixed order.
    pub fn with_flat(self, flat: &[f32]) -> Result<Self, LayoutMismatch> {
        if flat.len() != PARAMETER_COUNT {
            return Err(LayoutMismatch { got: flat.len(), expected: PARAMETER_COUNT });
        }
        Ok(self.map(&mut LoadFlat { source: flat, offset: 0 }))
    }

    /// The gradient of every parameter as one flat vector in the fixed order (zeros where none flowed).
    pub fn flat_gradients(&self, gradients: &Gradients) -> Vec<f32> {
        let mut visitor = FlattenGradients { gradients, out: Vec::with_capacity(PARAMETER_COUNT) };
        self.visit(&mut visitor);
        visitor.out
    }
}

struct Flatten {
    out: Vec<f32>,
}

impl ModuleVisitor for Flatten {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.out.extend(param.val().try_into_vec_as::<f32>().expect("parameters read back as f32"));
    }
}

struct FlattenGradients<'a> {
    gradients: &'a Gradients,
    out: Vec<f32>,
}

impl ModuleVisitor for FlattenGradients<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        match param.grad(self.gradients) {
            Some(g) => self.out.extend(g.try_into_vec_as::<f32>().expect("gradients read back as f32")),
            None => self.out.extend(std::iter::repeat_n(0.0f32, param.lazy_shape().num_elements())),
        }
    }
}

struct LoadFlat<'a> {
    source: &'a [f32],
    offset: usize,
}

impl ModuleMapper for LoadFlat<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, old, mapper) = param.consume();
        let shape = old.shape();
        let n = shape.num_elements();
        let chunk = self.source[self.offset..self.offset + n].to_vec();
        self.offset += n;
        let require_grad = old.is_require_grad();
        let mut new = Tensor::<D>::from_data(TensorData::new(chunk, shape), &old.device());
        if require_grad {
            new = new.require_grad();
        }
        Param::from_mapped_value(id, new, mapper)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parameter_count_and_order_match_the_layout() {
        assert_eq!(PARAMETER_COUNT, 173_958);
        let model = RelationalNet::new(&Device::flex());
        assert_eq!(model.num_params(), PARAMETER_COUNT);
        let flat = model.to_flat();
        assert_eq!(flat.len(), PARAMETER_COUNT);
        let sizes: usize = parameter_layout().iter().map(|(_, s)| s.iter().product::<usize>()).sum();
        assert_eq!(sizes, PARAMETER_COUNT);
        // Round trip through a fresh model (new random ids, new random init).
        let other = RelationalNet::new(&Device::flex()).with_flat(&flat).unwrap();
        assert_eq!(other.to_flat(), flat);
        assert!(RelationalNet::new(&Device::flex()).with_flat(&flat[1..]).is_err());
    }
}
