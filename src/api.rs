//! What the command line does, as functions that return data instead of
//! printing it: the Python package calls these, so that `cleartrace.inspect`
//! and `cleartrace inspect --json` give the same objects and the same errors.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use cleartrace_replay::replay::{replay_file, ReplayMode, ReplayOptions};
use serde_json::{json, Value};

use crate::cmd;

/// Episode files below the given files and directories (`*.mcap`,
/// recursively), as every command finds them.
pub fn mcap_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    crate::files::expand_mcap_paths(paths)
}

/// One file as `cleartrace inspect --json` prints it.
pub fn inspect(path: &Path) -> Result<Value> {
    let read = cleartrace_record::read_index(path)?;
    Ok(cmd::inspect::to_json(path, &read))
}

/// `cleartrace validate` of one file: the format's checks, and warnings
/// for objects the simulation cannot replay.
pub fn validate_file(path: &Path) -> cleartrace_record::ValidationReport {
    let mut r = cleartrace_record::validate_file(path);
    if let Some(h) = &r.header {
        r.warnings
            .extend(cleartrace_replay::replay::catalog_warnings(h));
    }
    r
}

/// A validation report as `cleartrace validate --json` prints it:
/// `{"path", "valid", "steps", "problems", "warnings"}`.
pub fn validation_json(r: &cleartrace_record::ValidationReport) -> Value {
    json!({
        "path": r.path,
        "valid": r.is_valid(),
        "steps": r.steps,
        "problems": r.problems,
        "warnings": r.warnings,
    })
}

/// [`validate_file`] as [`validation_json`].
pub fn validate(path: &Path) -> Result<Value> {
    Ok(validation_json(&validate_file(path)))
}

/// Whether `replay` of this file is a sim-to-real comparison: recorded
/// outside the simulation, with a scene to simulate.
pub(crate) fn is_sim_to_real(path: &Path) -> bool {
    cleartrace_record::read_index(path).is_ok_and(|idx| {
        let h = &idx.index.header;
        h.source != cleartrace_schemas::Source::Sim && h.is_simulable()
    })
}

/// Where the simulated run of a sim-to-real comparison of `path` is written.
pub(crate) fn sim_to_real_out(path: &Path, dir: &Path) -> PathBuf {
    dir.join(format!(
        "{}-sim.mcap",
        path.file_stem().unwrap_or_default().to_string_lossy()
    ))
}

/// Options of [`export`], as `cleartrace analyze export` takes them.
#[derive(Debug, Clone, Default)]
pub struct ExportRequest {
    pub runs: Vec<PathBuf>,
    pub out: PathBuf,
    pub jobs: Option<usize>,
    pub taxonomy_config: Option<PathBuf>,
    pub append: bool,
    pub run_name: Option<String>,
}

/// `cleartrace analyze export`; returns the dataset's manifest (`dataset.json`).
pub fn export(req: ExportRequest) -> Result<Value> {
    let args = cmd::analyze::ExportArgs {
        runs: req.runs,
        out: req.out,
        jobs: req.jobs,
        taxonomy_config: req.taxonomy_config,
        append: req.append,
        run_name: req.run_name,
        shard: None,
    };
    let manifest = cmd::analyze::export_manifest(&args)?;
    Ok(serde_json::to_value(&manifest)?)
}

/// `cleartrace replay FILE --json`: a simulated episode is re-executed
/// against its recorded replies (`mode`: `strict`, `sequential` or
/// `actions`) and the report names the first divergence; a real or ingested
/// episode that can be simulated gets the step-by-step sim-to-real
/// comparison instead (`{"kind": "sim_to_real", "steps": [...]}`). `out`
/// is where the replayed episode is written (a temporary directory if `None`).
pub fn replay(path: &Path, mode: &str, out: Option<&Path>) -> Result<Value> {
    let mode = match mode {
        "strict" => ReplayMode::Strict,
        "sequential" => ReplayMode::Sequential,
        "actions" => ReplayMode::Actions,
        other => {
            anyhow::bail!("unknown replay mode {other:?} (expected strict, sequential or actions)")
        }
    };
    if !path.is_file() {
        anyhow::bail!("{}: no such episode file", path.display());
    }
    if is_sim_to_real(path) {
        let dir = out
            .map(Path::to_path_buf)
            .unwrap_or_else(std::env::temp_dir);
        std::fs::create_dir_all(&dir).with_context(|| dir.display().to_string())?;
        let sim = sim_to_real_out(path, &dir);
        let gap = cleartrace_replay::replay::sim_to_real(path, &sim)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let agree = gap.iter().all(|g| g.agree);
        let episode_id = cleartrace_record::read_index(path)?.index.header.episode_id;
        return Ok(json!({
            "kind": "sim_to_real",
            "source": path,
            "episode_id": episode_id,
            "replayed": sim,
            "agree": agree,
            "exit_code": if agree { 0 } else { 1 },
            "steps": gap,
        }));
    }
    let opts = ReplayOptions {
        mode,
        out: out.map(|d| d.join(path.file_name().unwrap_or_default())),
        ..ReplayOptions::default()
    };
    if let Some(d) = out {
        std::fs::create_dir_all(d).with_context(|| d.display().to_string())?;
    }
    let report = replay_file(path, &opts);
    let mut v = serde_json::to_value(&report)?;
    v["kind"] = json!("replay");
    v["exit_code"] = json!(report.verdict.exit_code());
    Ok(v)
}
