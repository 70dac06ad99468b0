//! Checkpoints: the global parameters, the optimizer state and the version, in one safetensors file.
//!
//! Each parameter is stored under its layer name (`g1.weight` as `[60, 128]`, …, burn's `[d_input, d_output]`
//! layout), so PyTorch (`safetensors.torch.load_file`) or numpy (`safetensors.numpy.load_file`) read the weights
//! directly. The optimizer state is stored flat (`optimizer.square_avg`, or `optimizer.adam_m` and
//! `optimizer.adam_v`). The header metadata holds the version, the update count, the architecture and a CRC-32 of
//! all tensor bytes, so a corrupted file is refused even when it still parses.
//!
//! Writes are atomic: a temporary file in the same folder, fsync, rename, fsync of the folder. A crash leaves
//! either the old set of checkpoints or the new one, never a torn file under a checkpoint's name.

use std::collections::HashMap;
use std::fs::{self, File};
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use thiserror::Error;
use vsn_common::config::OptimizerKind;
use vsn_common::model::{ARCHITECTURE, PARAMETER_COUNT, RelationalNet, parameter_layout};
use vsn_common::optim::OptimizerState;

/// File name prefix and suffix: `checkpoint-000000001234.safetensors`.
const PREFIX: &str = "checkpoint-";
const SUFFIX: &str = ".safetensors";
/// The format tag in the metadata.
const FORMAT: &str = "vsn-checkpoint-v1";

/// Everything needed to resume training.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    /// The weight version: updates applied since the run began, across resumes.
    pub version: u64,
    /// Updates applied so far (the learning rate schedule follows it).
    pub updates: u64,
    /// The global parameters, flat, in the model's `LAYERS` order.
    pub params: Vec<f32>,
    /// The optimizer's running statistics, so that a resumed run steps as the interrupted one would.
    pub optimizer: OptimizerState,
}

/// Why a checkpoint could not be read or written.
#[derive(Debug, Error)]
pub enum CheckpointError {
    /// A write of the run dir failed.
    #[error(transparent)]
    Write(#[from] crate::run_dir::WriteError),
    /// The file system refused.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The file is not a valid safetensors file (truncated, garbage).
    #[error("{path}: not a readable safetensors file: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// The file parsed but its content is wrong or does not fit this model.
    #[error("{path}: {message}")]
    Content {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The newest valid checkpoint holds another optimizer's state than the config asks for.
    #[error("{} holds {found:?} optimizer state but the config asks for {wanted:?}; use --fresh to start over", path.display())]
    OptimizerMismatch {
        /// The newest valid checkpoint file.
        path: PathBuf,
        /// The optimizer its state is for.
        found: OptimizerKind,
        /// The optimizer of the config.
        wanted: OptimizerKind,
    },
    /// A folder given for its checkpoints holds none.
    #[error("{} holds no readable checkpoint", dir.display())]
    NoneFound {
        /// The folder.
        dir: PathBuf,
    },
    /// Checkpoints exist but none reads back.
    #[error("{} holds checkpoints but none is readable (newest: {newest}); use --fresh to start over", dir.display())]
    NoneReadable {
        /// The checkpoint folder.
        dir: PathBuf,
        /// Why the newest was refused.
        newest: Box<CheckpointError>,
    },
}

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
    let metadata = HashMap::from([
        ("format".to_owned(), FORMAT.to_owned()),
        ("architecture".to_owned(), layout.architecture.clone()),
        ("version".to_owned(), checkpoint.version.to_string()),
        ("updates".to_owned(), checkpoint.updates.to_string()),
        ("optimizer".to_owned(), optimizer.to_owned()),
        ("adam_steps".to_owned(), adam_steps.to_string()),
        ("crc32".to_owned(), checksum(sorted.iter().map(|t| t.bytes.as_slice()))),
    ]);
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
    Ok(Checkpoint { version: number("version")?, updates: number("updates")?, params, optimizer })
}

/// Reads one checkpoint file.
pub fn load(path: &Path) -> Result<Checkpoint, CheckpointError> {
    let bytes = fs::read(path).map_err(|source| CheckpointError::Io { path: path.to_owned(), source })?;
    decode(&bytes, path)
}

/// The checkpoint files of a folder, newest version first.
pub fn list(dir: &Path) -> Result<Vec<(u64, PathBuf)>, CheckpointError> {
    let entries = match fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(source) => return Err(CheckpointError::Io { path: dir.to_owned(), source }),
    };
    let mut found = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|source| CheckpointError::Io { path: dir.to_owned(), source })?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if let Some(version) = name.strip_prefix(PREFIX).and_then(|r| r.strip_suffix(SUFFIX))
            && let Ok(version) = version.parse::<u64>()
        {
            found.push((version, entry.path()));
        }
    }
    found.sort_by_key(|&(version, _)| std::cmp::Reverse(version));
    Ok(found)
}

/// What [`load_newest_valid`] found.
#[derive(Debug)]
pub struct NewestValid {
    /// The newest checkpoint that reads back whole, and its file; `None` when none does.
    pub found: Option<(PathBuf, Checkpoint)>,
    /// The newer files refused on the way, with why.
    pub refused: Vec<CheckpointError>,
}

/// The newest checkpoint of `dir` that reads back whole, and the newer ones refused on the way, with why.
pub fn load_newest_valid(dir: &Path) -> Result<NewestValid, CheckpointError> {
    let mut refused = Vec::new();
    for (_, path) in list(dir)? {
        match load(&path) {
            Ok(checkpoint) => return Ok(NewestValid { found: Some((path, checkpoint)), refused }),
            Err(error) => refused.push(error),
        }
    }
    Ok(NewestValid { found: None, refused })
}

impl NewestValid {
    /// The same, after a warning for each refused file.
    pub fn logged(self) -> Self {
        for error in &self.refused {
            tracing::warn!(%error, "checkpoint refused");
        }
        self
    }
}

impl Checkpoint {
    /// Version 0: weights initialised from `seed`, a zero optimizer state of `kind`.
    pub fn fresh(seed: u64, kind: OptimizerKind) -> Self {
        let device = burn::tensor::Device::flex();
        device.seed(seed);
        Checkpoint {
            version: 0,
            updates: 0,
            params: RelationalNet::new(&device).to_flat(),
            optimizer: OptimizerState::new(kind, PARAMETER_COUNT),
        }
    }
}

/// The state a learner starts from: the newest valid checkpoint of `dir`, or [`Checkpoint::fresh`] when there
/// is none or `fresh` asks for it. Checkpoints that exist but none of which reads back are an error, never a
/// silent fresh start, and so is a checkpoint of another optimizer than `kind`.
pub fn resume(dir: &Path, fresh: bool, seed: u64, kind: OptimizerKind) -> Result<Checkpoint, CheckpointError> {
    if fresh {
        match set_aside(dir)? {
            Some(aside) => tracing::info!(
                moved_to = %aside.display(),
                "starting from fresh weights (--fresh); the run dir's earlier checkpoints were moved aside"
            ),
            None => tracing::info!("starting from fresh weights (--fresh)"),
        }
        return Ok(Checkpoint::fresh(seed, kind));
    }
    let NewestValid { found, mut refused } = load_newest_valid(dir)?.logged();
    match found {
        Some((path, checkpoint)) if checkpoint.optimizer.kind() != kind => {
            Err(CheckpointError::OptimizerMismatch { path, found: checkpoint.optimizer.kind(), wanted: kind })
        }
        Some((path, checkpoint)) => {
            tracing::info!(path = %path.display(), version = checkpoint.version, "resumed from checkpoint");
            Ok(checkpoint)
        }
        None if refused.is_empty() => Ok(Checkpoint::fresh(seed, kind)),
        None => Err(CheckpointError::NoneReadable { dir: dir.to_owned(), newest: Box::new(refused.swap_remove(0)) }),
    }
}

/// An I/O error on `path`, for `map_err`.
fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError {
    let path = path.to_owned();
    move |source| CheckpointError::Io { path, source }
}

/// Moves the checkpoints in `dir` (an earlier run's) into a new `dir/previous-N/`, so that a fresh run's
/// checkpoints are the only ones a resume, `eval --checkpoint` or pruning sees; returns that folder, or `None`
/// when there was nothing to move. Nothing is deleted.
pub fn set_aside(dir: &Path) -> Result<Option<PathBuf>, CheckpointError> {
    let found = list(dir)?;
    if found.is_empty() {
        return Ok(None);
    }
    let aside = crate::run_dir::first_free(|n| dir.join(format!("previous-{n}")));
    fs::create_dir(&aside).map_err(io(&aside))?;
    for (_, path) in found {
        let to = aside.join(path.file_name().expect("a checkpoint file has a name"));
        fs::rename(&path, &to).map_err(io(&path))?;
    }
    File::open(dir).and_then(|d| d.sync_all()).map_err(io(dir))?;
    Ok(Some(aside))
}

/// The flat weights of a checkpoint file, or of the newest valid checkpoint of a run dir (its `checkpoints/`)
/// or of a checkpoint folder.
pub fn load_weights(path: &Path) -> Result<Vec<f32>, CheckpointError> {
    if path.is_dir() {
        let dir = if path.join("checkpoints").is_dir() { path.join("checkpoints") } else { path.to_owned() };
        let Some((_, checkpoint)) = load_newest_valid(&dir)?.logged().found else {
            return Err(CheckpointError::NoneFound { dir });
        };
        return Ok(checkpoint.params);
    }
    Ok(load(path)?.params)
}

/// Writes a checkpoint atomically into `dir` and keeps only the newest `keep`; returns its path.
pub fn save(dir: &Path, checkpoint: &Checkpoint, keep: usize) -> Result<PathBuf, CheckpointError> {
    fs::create_dir_all(dir).map_err(io(dir))?;
    let path = dir.join(format!("{PREFIX}{:012}{SUFFIX}", checkpoint.version));
    crate::run_dir::write_atomic(&path, &encode(checkpoint))?;
    for (_, old) in list(dir)?.into_iter().skip(keep.max(1)) {
        // A checkpoint that cannot be pruned only costs disk space.
        let _ = fs::remove_file(old);
    }
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(version: u64) -> Checkpoint {
        let params: Vec<f32> = (0..PARAMETER_COUNT).map(|i| (i as f32 * 0.001).sin()).collect();
        let mut optimizer = OptimizerState::new(OptimizerKind::Rmsprop, PARAMETER_COUNT);
        if let OptimizerState::Rmsprop { square_avg } = &mut optimizer {
            square_avg[7] = 0.5;
        }
        Checkpoint { version, updates: version * 2, params, optimizer }
    }

    #[test]
    fn fresh_moves_an_earlier_runs_checkpoints_aside_so_pruning_keeps_the_new_ones() {
        let dir = tempfile::tempdir().unwrap();
        for version in [500, 1000, 1500] {
            save(dir.path(), &sample(version), 3).unwrap();
        }
        let fresh = resume(dir.path(), true, 0, OptimizerKind::Rmsprop).unwrap();
        assert_eq!(fresh.version, 0);
        assert!(list(dir.path()).unwrap().is_empty(), "the earlier run's checkpoints are out of the way");
        let aside = list(&dir.path().join("previous-1")).unwrap();
        assert_eq!(aside.iter().map(|(v, _)| *v).collect::<Vec<_>>(), [1500, 1000, 500], "nothing deleted");
        // The new run's checkpoints are kept by pruning, and a resume finds the newest of them.
        for version in [10, 20, 30, 40] {
            save(dir.path(), &sample(version), 3).unwrap();
        }
        assert_eq!(list(dir.path()).unwrap().iter().map(|(v, _)| *v).collect::<Vec<_>>(), [40, 30, 20]);
        assert_eq!(resume(dir.path(), false, 0, OptimizerKind::Rmsprop).unwrap().version, 40);
        // A second fresh start takes the next folder.
        resume(dir.path(), true, 0, OptimizerKind::Rmsprop).unwrap();
        assert_eq!(list(&dir.path().join("previous-2")).unwrap().len(), 3);
        assert_eq!(list(&dir.path().join("previous-1")).unwrap().len(), 3);
    }

    #[test]
    fn the_same_checkpoint_encodes_to_the_same_bytes_and_decodes_back() {
        // Seven metadata keys in a `HashMap`: without the sorted header, two encodings almost never agree.
        let checkpoint = sample(12);
        let first = encode(&checkpoint);
        for _ in 0..8 {
            assert!(encode(&checkpoint) == first, "an encoding differs from the first");
        }
        assert_eq!(decode(&first, Path::new("mem")).unwrap(), checkpoint);
    }

    #[test]
    fn round_trip_and_newest_first() {
        let dir = tempfile::tempdir().unwrap();
        for version in [3, 10, 7] {
            save(dir.path(), &sample(version), 2).unwrap();
        }
        let listed: Vec<u64> = list(dir.path()).unwrap().into_iter().map(|(v, _)| v).collect();
        assert_eq!(listed, vec![10, 7], "keeps the newest two");
        let NewestValid { found, refused } = load_newest_valid(dir.path()).unwrap();
        assert!(refused.is_empty());
        assert_eq!(found.unwrap().1, sample(10));
    }

    #[test]
    fn corrupt_and_truncated_files_are_refused_and_skipped() {
        let dir = tempfile::tempdir().unwrap();
        save(dir.path(), &sample(1), 5).unwrap();
        let flipped = save(dir.path(), &sample(2), 5).unwrap();
        let truncated = save(dir.path(), &sample(3), 5).unwrap();
        let mut bytes = fs::read(&flipped).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0x40;
        fs::write(&flipped, bytes).unwrap();
        let bytes = fs::read(&truncated).unwrap();
        fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();

        let NewestValid { found, refused } = load_newest_valid(dir.path()).unwrap();
        assert_eq!(found.unwrap().1.version, 1);
        let messages: Vec<String> = refused.iter().map(ToString::to_string).collect();
        assert_eq!(messages.len(), 2, "{messages:?}");
        assert!(messages[0].contains("not a readable safetensors file"), "{messages:?}");
        assert!(messages[1].contains("checksum mismatch"), "{messages:?}");
    }
}
