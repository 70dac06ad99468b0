//! The run dir's file-system rules, for every file a run leaves (checkpoints, `config.toml`, `cpu.txt`, the
//! metrics kept aside): writes that a crash cannot tear, and numbered places for what is kept aside.

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use thiserror::Error;

/// A file of the run dir that could not be written.
#[derive(Debug, Error)]
#[error("cannot write {}: {source}", path.display())]
pub struct WriteError {
    /// The file (or the temporary file or folder the write went through).
    pub path: PathBuf,
    /// What the OS said.
    pub source: std::io::Error,
}

/// The first of `path(1)`, `path(2)`, … that does not exist yet: where something kept aside goes.
pub fn first_free(path: impl Fn(u32) -> PathBuf) -> PathBuf {
    (1..).map(path).find(|candidate| !candidate.exists()).expect("some numbered path is free")
}

/// Writes `bytes` to `path` so that a crash leaves the old file or the new one, never a part: a hidden temporary
/// file beside it, fsync, rename over `path`, fsync of the folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    let failed = |path: &Path| {
        let path = path.to_owned();
        move |source| WriteError { path, source }
    };
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("file");
    let temp = dir.join(format!(".{name}.tmp"));
    let written = File::create(&temp).and_then(|mut file| {
        file.write_all(bytes)?;
        file.sync_all()
    });
    if let Err(source) = written {
        // A part-written file would hold space a full disk needs back (and the next try would meet it).
        let _ = fs::remove_file(&temp);
        return Err(WriteError { path: temp, source });
    }
    fs::rename(&temp, path).map_err(failed(path))?;
    File::open(dir).and_then(|d| d.sync_all()).map_err(failed(dir))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_atomic_write_replaces_the_file_and_leaves_no_temporary_one() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("config.toml");
        write_atomic(&path, b"old").unwrap();
        write_atomic(&path, b"new").unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"new");
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1, "no temporary file left");
        let refused = write_atomic(&dir.path().join("missing/config.toml"), b"x").unwrap_err();
        assert!(refused.to_string().contains("missing/.config.toml.tmp"), "{refused}");
        assert_eq!(first_free(|n| dir.path().join(format!("config-{n}.toml"))), dir.path().join("config-1.toml"));
    }
}
