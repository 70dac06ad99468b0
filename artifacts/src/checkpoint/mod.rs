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
//!
//! `format` holds the file's bytes (tensors, metadata, checksum); this module the files of a checkpoint folder.

use std::fs::{self, File};
use std::path::{Path, PathBuf};

use thiserror::Error;
use vsn_common::config::{OptimizerKind, RunConfig, TrainingConfig};
use vsn_common::model::{PARAMETER_COUNT, RelationalNet};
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
    /// Gradients used so far.
    pub updates: u64,
    /// Where the training schedules are (the learning rate's, and the actors' loss and entropy schedules): the
    /// experience used, in pushes of the run config's size, so `updates` while every push is of that size; under
    /// AdaScale advanced by its gain per update instead. Stored only where it differs from `updates`.
    pub schedule: f64,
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
    /// An average asks for more checkpoints than the folder holds readable, or for none.
    #[error("{}: an average of the newest {wanted} checkpoints needs {wanted} readable ones, it holds {found}", dir.display())]
    TooFewToAverage {
        /// The checkpoint folder.
        dir: PathBuf,
        /// The checkpoints asked for.
        wanted: usize,
        /// The readable checkpoints found.
        found: usize,
    },
    /// An average of several checkpoints was asked of one checkpoint file.
    #[error("{}: an average of the newest {wanted} checkpoints needs a run dir or a checkpoint folder, not a file", path.display())]
    AverageOfFile {
        /// The file.
        path: PathBuf,
        /// The checkpoints asked for.
        wanted: usize,
    },
    /// The config.toml of the run a checkpoint belongs to does not read back.
    #[error("cannot read the training settings the run was trained with from {}: {source}", path.display())]
    RunConfig {
        /// The run's config.toml.
        path: PathBuf,
        /// Why.
        source: vsn_common::ConfigError,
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

mod format;
#[cfg(test)]
mod tests;

pub use format::{Layout, decode, decode_with, encode, encode_with};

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
            schedule: 0.0,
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
        let dir = checkpoint_dir(path);
        let Some((_, checkpoint)) = load_newest_valid(&dir)?.logged().found else {
            return Err(CheckpointError::NoneFound { dir });
        };
        return Ok(checkpoint.params);
    }
    Ok(load(path)?.params)
}

/// The training settings of the run the policy at `path` belongs to (a run dir, or a checkpoint file in a run
/// dir's `checkpoints/`), from the run's `config.toml`: what a trained policy is beside its weights (its prior,
/// `vsn_common::a3c::PolicyPrior::of`). `None` where there is no such file (a checkpoint kept on its own).
pub fn recorded_training(path: &Path) -> Result<Option<TrainingConfig>, CheckpointError> {
    let run_dir = if path.is_dir() { Some(path) } else { path.parent().and_then(Path::parent) };
    let Some(config) = run_dir.map(|dir| dir.join("config.toml")).filter(|config| config.is_file()) else {
        return Ok(None);
    };
    match RunConfig::from_file(&config) {
        Ok(run) => Ok(Some(run.training)),
        Err(source) => Err(CheckpointError::RunConfig { path: config, source }),
    }
}

/// The checkpoint folder of a run dir (its `checkpoints/`), or `dir` itself when it has none.
fn checkpoint_dir(dir: &Path) -> PathBuf {
    let inner = dir.join("checkpoints");
    if inner.is_dir() { inner } else { dir.to_owned() }
}

/// The weights of a run: the newest valid checkpoint's ([`load_weights`]) when `last` is 1, otherwise the
/// element-wise mean of the newest `last` valid checkpoints' weights (checkpoint averaging, as Polyak averaging
/// over the run's last stretch: single checkpoints differ by more than their evaluation's interval), with the
/// versions averaged, newest first. Unreadable files are skipped with a warning, as a resume skips them; fewer
/// readable checkpoints than `last`, or `last` 0, is an error, never a smaller average.
pub fn load_averaged_weights(path: &Path, last: usize) -> Result<(Vec<f32>, Vec<u64>), CheckpointError> {
    if !path.is_dir() {
        if last != 1 {
            return Err(CheckpointError::AverageOfFile { path: path.to_owned(), wanted: last });
        }
        let checkpoint = load(path)?;
        return Ok((checkpoint.params, vec![checkpoint.version]));
    }
    let dir = checkpoint_dir(path);
    let mut sum = vec![0.0f64; PARAMETER_COUNT];
    let mut versions = Vec::with_capacity(last);
    for (_, file) in list(&dir)? {
        if versions.len() == last {
            break;
        }
        match load(&file) {
            Ok(checkpoint) => {
                for (total, &value) in sum.iter_mut().zip(&checkpoint.params) {
                    *total += f64::from(value);
                }
                versions.push(checkpoint.version);
            }
            Err(error) => tracing::warn!(%error, "checkpoint refused"),
        }
    }
    if last == 0 || versions.len() < last {
        return Err(CheckpointError::TooFewToAverage { dir, wanted: last, found: versions.len() });
    }
    let n = versions.len() as f64;
    Ok((sum.into_iter().map(|total| (total / n) as f32).collect(), versions))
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
