//! What the command line does, as functions that return data instead of
//! printing it: the command line and the Python package both call these, so
//! that `cleartrace.inspect` and `cleartrace inspect --json` give the same
//! objects and the same errors. Nothing here prints or draws progress; long
//! work takes callbacks.

pub mod batch;
pub mod counterfactual;
pub mod date;
pub mod files;
pub mod report;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use cleartrace_analyze::dataset::{self, DatasetManifest, ExportOptions, RunInput};
use cleartrace_analyze::taxonomy::TaxonomyConfig;
use cleartrace_replay::replay::{replay_file, ReplayMode, ReplayOptions};
use serde_json::{json, Value};

/// Progress of long work, for a caller that shows it: each stage starts
/// with its total, counts its items and finishes.
pub trait Progress: Sync {
    fn start(&self, label: &'static str, total: u64);
    fn inc(&self);
    fn finish(&self);
}

/// Progress nobody watches.
pub struct NoProgress;

impl Progress for NoProgress {
    fn start(&self, _: &'static str, _: u64) {}
    fn inc(&self) {}
    fn finish(&self) {}
}

/// Episode files below the given files and directories (`*.mcap`,
/// recursively), as every command finds them.
pub fn mcap_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    crate::files::expand_mcap_paths(paths)
}

/// One file as `cleartrace inspect --json` prints it.
pub fn inspect(path: &Path) -> Result<Value> {
    let read = cleartrace_record::read_index(path)?;
    Ok(inspect_json(path, &read))
}

/// The episode time of a file: the end of its last step.
pub fn duration_s(read: &cleartrace_record::IndexRead) -> f64 {
    read.index
        .steps
        .last()
        .map(|s| s.t_end_ns as f64 * 1e-9)
        .unwrap_or(0.0)
}

/// [`inspect`] of an index already read. A target or level the recording
/// does not state (a boundary recording without `--scene`) is null.
pub fn inspect_json(path: &Path, read: &cleartrace_record::IndexRead) -> Value {
    let h = &read.index.header;
    let target = Some(h.scene.target.name.as_str()).filter(|t| !t.is_empty());
    let level = Some(h.scene.level).filter(|l| *l > 0);
    json!({
        "path": path,
        "file_bytes": read.file_bytes,
        "messages": read.messages,
        "from_summary": read.from_summary,
        "damage": read.damage,
        "episode_id": h.episode_id,
        "source": h.source,
        "method": h.method,
        "planner": h.planner.kind,
        "model": h.planner.request.model,
        "scene_id": h.scene.scene_id,
        "target": target,
        "level": level,
        "scene_index": h.scene.scene_index,
        "duration_s": duration_s(read),
        "steps": read.index.steps,
        "outcome": read.index.outcome,
    })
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
pub fn is_sim_to_real(path: &Path) -> bool {
    cleartrace_record::read_index(path).is_ok_and(|idx| {
        let h = &idx.index.header;
        h.source != cleartrace_schemas::Source::Sim && h.is_simulable()
    })
}

/// Where the simulated run of a sim-to-real comparison of `path` is written.
pub fn sim_to_real_out(path: &Path, dir: &Path) -> PathBuf {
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
    /// Only this shard of each run's files (by their path in the run).
    pub shard: Option<cleartrace_schemas::Shard>,
}

/// `cleartrace analyze export`; returns the dataset's manifest (`dataset.json`).
pub fn export(req: ExportRequest) -> Result<Value> {
    let manifest = export_dataset(&req, None, None)?;
    Ok(serde_json::to_value(&manifest)?)
}

/// The export itself, printing nothing: `on_total` hears how many files
/// there are, `on_file` each one read (a progress bar's two calls).
pub fn export_dataset(
    req: &ExportRequest,
    on_total: Option<&dyn Fn(u64)>,
    on_file: Option<&(dyn Fn() + Sync)>,
) -> Result<DatasetManifest> {
    let taxonomy = match (&req.taxonomy_config, req.append) {
        (Some(p), _) => TaxonomyConfig::load(p)?,
        // Appended rows use the thresholds the dataset was made with.
        (None, true) => dataset::read_manifest(&req.out)?.taxonomy,
        (None, false) => TaxonomyConfig::default(),
    };
    let mut runs = runs_of(&req.runs)?;
    if let Some(name) = &req.run_name {
        if runs.len() != 1 {
            anyhow::bail!("--run-name names one run, and {} were given", runs.len());
        }
        if let Err(why) = cleartrace_schemas::check_file_name(name) {
            anyhow::bail!("--run-name {why}");
        }
        runs[0].name = name.clone();
    }
    if let Some(shard) = req.shard {
        for r in &mut runs {
            let root = r.root.clone();
            r.files.retain(|f| {
                let key = f
                    .strip_prefix(&root)
                    .unwrap_or(f)
                    .to_string_lossy()
                    .into_owned();
                shard.contains(&key)
            });
        }
    }
    if let Some(f) = on_total {
        f(runs.iter().map(|r| r.files.len() as u64).sum());
    }
    export_runs(
        &runs,
        &req.out,
        cleartrace_record::parallel::jobs_or_all_cores(req.jobs),
        taxonomy,
        req.append,
        on_file,
    )
}

/// Exports `runs` into the dataset at `out` (added to it with `append`),
/// printing nothing.
pub fn export_runs(
    runs: &[RunInput],
    out: &Path,
    jobs: usize,
    taxonomy: TaxonomyConfig,
    append: bool,
    on_file: Option<&(dyn Fn() + Sync)>,
) -> Result<DatasetManifest> {
    let opts = ExportOptions {
        jobs,
        taxonomy,
        on_file,
    };
    Ok(if append {
        dataset::export_append(runs, out, &opts)?
    } else {
        dataset::export(runs, out, &opts)?
    })
}

/// The runs of the given directories and files: a directory is a run of
/// the episode files below it (an empty run when it holds none); a file
/// belongs to the run of its directory.
pub fn runs_of(paths: &[PathBuf]) -> Result<Vec<RunInput>> {
    let mut runs: Vec<RunInput> = Vec::new();
    for p in paths {
        let meta = std::fs::metadata(p).with_context(|| format!("{}: cannot read", p.display()))?;
        let (root, files) = if meta.is_dir() {
            let files = crate::files::expand_mcap_paths_or_none(std::slice::from_ref(p))?;
            // The run of a shard that got nothing to do: an empty run, so
            // that the gathering step of an array job takes it in stride.
            (p.clone(), files)
        } else {
            (
                p.parent().map(Path::to_path_buf).unwrap_or_default(),
                vec![p.clone()],
            )
        };
        // `./runs/x` and `runs/x/a.mcap` are the same run.
        let root = std::fs::canonicalize(&root).unwrap_or(root);
        let files: Vec<PathBuf> = files
            .into_iter()
            .map(|f| std::fs::canonicalize(&f).unwrap_or(f))
            .collect();
        let name = root
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "run".into());
        if let Some(r) = runs.iter_mut().find(|r| r.root == root) {
            r.files.extend(files);
        } else {
            runs.push(RunInput { name, root, files });
        }
    }
    for r in &mut runs {
        r.files.sort();
        r.files.dedup();
    }
    Ok(runs)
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

/// The error and its causes, `a: b: c`, leaving out a cause whose text the
/// message before it already holds (library errors that name their path and
/// OS error also carry that OS error as their source). The command line
/// prints it; the Python package raises it.
pub fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}
