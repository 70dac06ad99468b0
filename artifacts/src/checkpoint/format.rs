//! A checkpoint's bytes: each parameter tensor under its layer name, the optimizer state flat, and metadata
//! (format, version, updates, architecture, CRC-32 of the tensor bytes) that `decode` checks before it trusts them.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use vsn_common::model::{ARCHITECTURE, parameter_layout};
use vsn_common::optim::OptimizerState;

use super::{Checkpoint, CheckpointError, FORMAT};

fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn f32_values(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// One tensor of a checkpoint file.
struct NamedTensor {
    /// Its name in the file, e.g. `g1.weight`.
    name: String,
    shape: Vec<usize>,
    /// Little-endian f32 bytes.
    bytes: Vec<u8>,
}

/// What a checkpoint file holds: the architecture line its metadata names and the parameter tensors, by name and
/// shape, in the flat order of `Checkpoint::params`. The model's is [`Layout::model`]; a smaller one lets the
/// fuzz target reach past the checks with inputs of a few kilobytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    /// The `architecture` metadata a file of this layout carries.
    pub architecture: String,
    /// The parameter tensors, by name and shape.
    pub tensors: Vec<(String, Vec<usize>)>,
}

impl Layout {
    /// The model's: `model::ARCHITECTURE` and `model::parameter_layout`.
    pub fn model() -> Self {
        Self { architecture: ARCHITECTURE.to_owned(), tensors: parameter_layout() }
    }

    /// Parameters in all.
    pub fn count(&self) -> usize {
        self.tensors.iter().map(|(_, shape)| shape.iter().product::<usize>()).sum()
    }
}

/// The named tensors of a checkpoint of `layout`, in a fixed order.
fn tensors(checkpoint: &Checkpoint, layout: &Layout) -> Vec<NamedTensor> {
    let mut out = Vec::new();
    let mut offset = 0;
    for (name, shape) in layout.tensors.iter().cloned() {
        let n: usize = shape.iter().product();
        out.push(NamedTensor { name, shape, bytes: f32_bytes(&checkpoint.params[offset..offset + n]) });
        offset += n;
    }
    match &checkpoint.optimizer {
        OptimizerState::Rmsprop { square_avg } => {
            out.push(NamedTensor {
                name: "optimizer.square_avg".into(),
                shape: vec![square_avg.len()],
                bytes: f32_bytes(square_avg),
            });
        }
        OptimizerState::Adam { m, v, .. } => {
            out.push(NamedTensor { name: "optimizer.adam_m".into(), shape: vec![m.len()], bytes: f32_bytes(m) });
            out.push(NamedTensor { name: "optimizer.adam_v".into(), shape: vec![v.len()], bytes: f32_bytes(v) });
        }
    }
    out
}

fn checksum<'a>(chunks: impl IntoIterator<Item = &'a [u8]>) -> String {
    let mut hasher = crc32fast::Hasher::new();
    for chunk in chunks {
        hasher.update(chunk);
    }
    format!("{:08x}", hasher.finalize())
}

/// The checkpoint as safetensors bytes.
pub fn encode(checkpoint: &Checkpoint) -> Vec<u8> {
    encode_with(checkpoint, &Layout::model())
}

/// The checkpoint as safetensors bytes of `layout`.
pub fn encode_with(checkpoint: &Checkpoint, layout: &Layout) -> Vec<u8> {
    assert_eq!(checkpoint.params.len(), layout.count(), "checkpoint of another layout");
    let tensors = tensors(checkpoint, layout);
    let (optimizer, adam_steps) = match &checkpoint.optimizer {
        OptimizerState::Rmsprop { .. } => ("rmsprop", 0),
        OptimizerState::Adam { steps, .. } => ("adam", *steps),
    };
    // The CRC covers the tensors in name order, the order safetensors lays them out in.
    let mut sorted: Vec<&NamedTensor> = tensors.iter().collect();
    sorted.sort_by(|a, b| a.name.cmp(&b.name));
    let mut metadata = HashMap::from([
        ("format".to_owned(), FORMAT.to_owned()),
        ("architecture".to_owned(), layout.architecture.clone()),
        ("version".to_owned(), checkpoint.version.to_string()),
        ("updates".to_owned(), checkpoint.updates.to_string()),
        ("optimizer".to_owned(), optimizer.to_owned()),
        ("adam_steps".to_owned(), adam_steps.to_string()),
        ("crc32".to_owned(), checksum(sorted.iter().map(|t| t.bytes.as_slice()))),
    ]);
    // Only where it differs from the gradients used (AdaScale, smaller pushes): every other run's files stay as
    // they were.
    if checkpoint.schedule != checkpoint.updates as f64 {
        metadata.insert("schedule".to_owned(), checkpoint.schedule.to_string());
    }
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|t| {
            (t.name.clone(), TensorView::new(Dtype::F32, t.shape.clone(), &t.bytes).expect("shape matches the bytes"))
        })
        .collect();
    canonical_header(safetensors::serialize(views, Some(metadata)).expect("checkpoint tensors serialise"))
}

/// safetensors writes the metadata from a `HashMap`, whose order differs from one map to the next; a checkpoint's
/// bytes must depend on its content only (a reproducible run's checkpoints are compared byte for byte). So the
/// JSON header is written again with its keys sorted (readers take the tensors in any order: each names its
/// offsets), and padded with spaces to the length it had.
fn canonical_header(mut bytes: Vec<u8>) -> Vec<u8> {
    let length: [u8; 8] = bytes[..8].try_into().expect("safetensors starts with the header length");
    let end = 8 + u64::from_le_bytes(length) as usize;
    // serde_json's maps are sorted by key (its `preserve_order` feature is off).
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..end]).expect("safetensors writes a JSON header");
    let mut sorted = serde_json::to_vec(&header).expect("a JSON value serialises");
    assert!(sorted.len() <= end - 8, "the same JSON, reordered, has the same length");
    sorted.resize(end - 8, b' ');
    bytes[8..end].copy_from_slice(&sorted);
    bytes
}

/// Reads a checkpoint from safetensors bytes, checking the format, the architecture, every shape and the CRC.
pub fn decode(bytes: &[u8], path: &Path) -> Result<Checkpoint, CheckpointError> {
    decode_with(bytes, path, &Layout::model())
}

/// [`decode`] for a file of `layout`.
pub fn decode_with(bytes: &[u8], path: &Path, layout: &Layout) -> Result<Checkpoint, CheckpointError> {
    let count = layout.count();
    let format_err = |message: String| CheckpointError::Format { path: path.to_owned(), message };
    let content_err = |message: String| CheckpointError::Content { path: path.to_owned(), message };
    let (_, metadata) = SafeTensors::read_metadata(bytes).map_err(|e| format_err(e.to_string()))?;
    let file = SafeTensors::deserialize(bytes).map_err(|e| format_err(e.to_string()))?;
    let meta = metadata.metadata().clone().ok_or_else(|| content_err("no metadata".into()))?;
    let field = |key: &str| meta.get(key).cloned().ok_or_else(|| content_err(format!("metadata lacks {key:?}")));
    let number = |key: &str| -> Result<u64, CheckpointError> {
        field(key)?.parse().map_err(|_| content_err(format!("metadata {key:?} is not a number")))
    };
    if field("format")? != FORMAT {
        return Err(content_err(format!("format {:?}, expected {FORMAT:?}", field("format")?)));
    }
    if field("architecture")? != layout.architecture {
        return Err(content_err(format!(
            "architecture {:?} differs from this build's {:?}",
            field("architecture")?,
            layout.architecture
        )));
    }
    let mut names: Vec<String> = file.names().into_iter().map(ToString::to_string).collect();
    names.sort();
    let expected_crc =
        checksum(names.iter().map(|name| file.tensor(name).map(|t| t.data()).unwrap_or_default()).collect::<Vec<_>>());
    if field("crc32")? != expected_crc {
        return Err(content_err(format!(
            "checksum mismatch (stored {}, computed {expected_crc}): the file is corrupted",
            field("crc32")?
        )));
    }
    let read = |name: &str, shape: &[usize]| -> Result<Vec<f32>, CheckpointError> {
        let tensor = file.tensor(name).map_err(|_| content_err(format!("tensor {name:?} is missing")))?;
        if tensor.dtype() != Dtype::F32 || tensor.shape() != shape {
            return Err(content_err(format!(
                "tensor {name:?} is {:?} {:?}, expected F32 {shape:?}",
                tensor.dtype(),
                tensor.shape()
            )));
        }
        Ok(f32_values(tensor.data()))
    };
    let mut params = Vec::with_capacity(count);
    for (name, shape) in &layout.tensors {
        params.extend(read(name, shape)?);
    }
    let optimizer = match field("optimizer")?.as_str() {
        "rmsprop" => OptimizerState::Rmsprop { square_avg: read("optimizer.square_avg", &[count])? },
        "adam" => OptimizerState::Adam {
            m: read("optimizer.adam_m", &[count])?,
            v: read("optimizer.adam_v", &[count])?,
            steps: number("adam_steps")?,
        },
        other => return Err(content_err(format!("unknown optimizer {other:?}"))),
    };
    if let Some(index) = params.iter().position(|v| !v.is_finite()) {
        return Err(content_err(format!("parameter {index} is not finite")));
    }
    let updates = number("updates")?;
    let schedule = match meta.get("schedule") {
        None => updates as f64,
        Some(text) => match text.parse::<f64>() {
            Ok(schedule) if schedule.is_finite() && schedule >= 0.0 => schedule,
            _ => return Err(content_err(format!("metadata \"schedule\" is not a number at or above 0: {text:?}"))),
        },
    };
    Ok(Checkpoint { version: number("version")?, updates, schedule, params, optimizer })
}
