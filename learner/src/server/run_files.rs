//! What a learner start does to its run dir besides checkpoints: the config's changes kept, the CPU recorded, the
//! metrics and TensorBoard events of an earlier run set aside, this start's TensorBoard file opened.

use std::path::PathBuf;

use anyhow::{Context, Result};
use vsn_artifacts::run_dir;

use super::board::{self, TENSORBOARD_DIR};
use super::options::ServeOptions;

/// The run dir's metrics file: one [`MetricsRecord`](super::MetricsRecord) a line.
pub const METRICS_FILE: &str = "metrics.jsonl";

/// When the run dir records another run config than `new` (TOML), says which keys changed and keeps the
/// recorded one as `config-previous-N.toml`, so that a changed scenario or setting is never swapped in silently.
pub(super) fn record_config_change(run_dir: &std::path::Path, new: &str) -> Result<()> {
    let path = run_dir.join("config.toml");
    let Ok(old) = std::fs::read_to_string(&path) else { return Ok(()) };
    let changes = config_changes(&old, new);
    if changes.is_empty() {
        return Ok(());
    }
    let kept = run_dir::first_free(|n| run_dir.join(format!("config-previous-{n}.toml")));
    run_dir::write_atomic(&kept, old.as_bytes()).with_context(|| format!("cannot write {}", kept.display()))?;
    tracing::warn!(
        changes = %changes.join(", "),
        kept = %kept.display(),
        "the run config differs from the one this run dir recorded; the recorded one is kept"
    );
    Ok(())
}

/// The keys whose values differ between two run configs (TOML), as `key: old → new`; a recorded config that no
/// longer parses is one change.
pub(super) fn config_changes(old: &str, new: &str) -> Vec<String> {
    fn flatten(prefix: &str, value: &toml::Value, out: &mut std::collections::BTreeMap<String, String>) {
        match value {
            toml::Value::Table(table) => {
                for (key, value) in table {
                    let key = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
                    flatten(&key, value, out);
                }
            }
            other => {
                out.insert(prefix.to_owned(), other.to_string());
            }
        }
    }
    let parse = |text: &str| text.parse::<toml::Table>().map(toml::Value::Table);
    let (Ok(old), Ok(new)) = (parse(old), parse(new)) else {
        return vec!["the recorded config.toml does not parse".into()];
    };
    let (mut before, mut after) = Default::default();
    flatten("", &old, &mut before);
    flatten("", &new, &mut after);
    let keys: std::collections::BTreeSet<&String> = before.keys().chain(after.keys()).collect();
    keys.into_iter()
        .filter(|key| before.get(*key) != after.get(*key))
        .map(|key| {
            let show = |v: Option<&String>| v.cloned().unwrap_or_else(|| "(unset)".into());
            format!("{key}: {} → {}", show(before.get(key)), show(after.get(key)))
        })
        .collect()
}

/// The event file of this start, after moving a fresh run's predecessors aside (to `tensorboard/previous-N`,
/// which TensorBoard shows as a run of its own); none, said once, when it cannot be written.
pub(super) fn open_events(options: &ServeOptions, start_version: u64, config_toml: &str) -> Option<board::StartEvents> {
    let dir = options.run_dir.join(TENSORBOARD_DIR);
    if options.fresh
        && let Err(error) = set_aside_events(&dir)
    {
        tracing::warn!(%error, dir = %dir.display(), "cannot move the earlier run's TensorBoard events aside");
    }
    match board::StartEvents::create(&options.run_dir, start_version, config_toml) {
        Ok(board) => {
            tracing::info!(path = %board.path().display(), "TensorBoard events");
            Some(board)
        }
        Err(error) => {
            tracing::warn!(%error, dir = %dir.display(), "cannot write TensorBoard events; training goes on without");
            None
        }
    }
}

/// Moves the event files directly in `dir` into `dir/previous-N`.
pub(super) fn set_aside_events(dir: &std::path::Path) -> std::io::Result<()> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Ok(()) };
    let files: Vec<PathBuf> = entries
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|path| path.is_file() && path.file_name().is_some_and(|n| n.to_string_lossy().contains("tfevents")))
        .collect();
    if files.is_empty() {
        return Ok(());
    }
    let aside = run_dir::first_free(|n| dir.join(format!("previous-{n}")));
    std::fs::create_dir_all(&aside)?;
    for file in files {
        std::fs::rename(&file, aside.join(file.file_name().expect("a file name")))?;
    }
    Ok(())
}

/// The run dir's record of the CPU its checkpoints were computed on.
pub const CPU_FILE: &str = "cpu.txt";

/// This machine's CPU model (`/proc/cpuinfo`'s model name; the architecture where there is none).
pub fn cpu_model() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = info.lines().find_map(|line| {
        let (key, value) = line.split_once(':')?;
        matches!(key.trim(), "model name" | "Processor" | "cpu model").then(|| value.trim().to_owned())
    });
    model.filter(|m| !m.is_empty()).unwrap_or_else(|| std::env::consts::ARCH.to_owned())
}

/// Records this machine's CPU model in the run dir; a resumed reproducible run on another model is warned
/// about, since the matrix kernels are chosen at run time by CPU and bit-identical runs need the same binary on
/// the same CPU model.
pub(super) fn record_cpu(run_dir: &std::path::Path, fresh: bool, reproducible: bool) -> Result<()> {
    let path = run_dir.join(CPU_FILE);
    let here = cpu_model();
    if !fresh
        && reproducible
        && let Ok(recorded) = std::fs::read_to_string(&path)
        && recorded.trim() != here
    {
        tracing::warn!(
            recorded = %recorded.trim(),
            here = %here,
            "this reproducible run was computed on another CPU model: resumed here, its updates may differ in the \
             last bits from a run that stayed there"
        );
    }
    run_dir::write_atomic(&path, format!("{here}\n").as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Moves a fresh run's predecessor's `metrics.jsonl` aside (to `metrics-previous-N.jsonl`), so that the run dir's
/// file holds this run only and `learner plot` never mixes two.
pub(super) fn set_aside_metrics(run_dir: &std::path::Path) -> Result<()> {
    let path = run_dir.join(METRICS_FILE);
    if !path.exists() {
        return Ok(());
    }
    let aside = run_dir::first_free(|n| run_dir.join(format!("metrics-previous-{n}.jsonl")));
    std::fs::rename(&path, &aside)
        .with_context(|| format!("cannot move {} aside to {}", path.display(), aside.display()))?;
    tracing::info!(kept = %aside.display(), "a fresh run: the earlier run's metrics are kept aside");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use vsn_common::config::RunConfig;

    #[test]
    fn a_changed_run_config_is_said_and_the_recorded_one_kept() {
        let dir = tempfile::tempdir().unwrap();
        let first = RunConfig::default();
        record_config_change(dir.path(), &first.to_toml_string()).unwrap();
        assert!(!dir.path().join("config-previous-1.toml").exists(), "nothing recorded before: nothing kept");
        std::fs::write(dir.path().join("config.toml"), first.to_toml_string()).unwrap();
        record_config_change(dir.path(), &first.to_toml_string()).unwrap();
        assert!(!dir.path().join("config-previous-1.toml").exists(), "the same config: nothing kept");
        let mut second = first.clone();
        second.training.lr = 1e-3;
        second.scenario.sensors.count = vsn_common::config::Span::new(3, 3);
        let changes = config_changes(&first.to_toml_string(), &second.to_toml_string());
        assert_eq!(changes.len(), 2, "{changes:?}");
        assert!(changes.iter().any(|c| c.starts_with("training.lr: 0.0007 → 0.001")), "{changes:?}");
        assert!(changes.iter().any(|c| c.starts_with("scenario.sensors.count:")), "{changes:?}");
        record_config_change(dir.path(), &second.to_toml_string()).unwrap();
        let kept = std::fs::read_to_string(dir.path().join("config-previous-1.toml")).unwrap();
        assert_eq!(RunConfig::from_toml_str(&kept).unwrap(), first, "the recorded one is kept whole");
        assert_eq!(config_changes("not [toml", &first.to_toml_string()), ["the recorded config.toml does not parse"]);
    }

    #[test]
    fn the_run_dir_records_its_cpu_model() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(CPU_FILE), "Some Other CPU\n").unwrap();
        record_cpu(dir.path(), false, true).unwrap();
        assert_eq!(std::fs::read_to_string(dir.path().join(CPU_FILE)).unwrap().trim(), cpu_model());
        assert!(!cpu_model().is_empty());
    }
}
