//! Batch recording: a run directory of episodes, one per scene, recorded in
//! parallel, resumable, with a manifest rewritten after every episode so
//! that a killed run still says what it holds. `cleartrace record` and
//! `cleartrace bench` are this function with a progress bar and a summary.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

use anyhow::{bail, Context, Result};
use cleartrace_record::durable::{self, DirLock, Durability};
use cleartrace_replay::engine::{run_episode, EngineConfig};
use cleartrace_replay::planners::PlannerSpec;
use cleartrace_replay::prompt::PromptTemplate;
use cleartrace_schemas::{Method, SceneConfig, Shard};
use serde::Serialize;

/// A batch of episodes to record into one run directory.
#[derive(Debug, Clone)]
pub struct RecordRun {
    /// The scenes, in the order they were listed.
    pub scenes: Vec<SceneConfig>,
    /// Where the scenes came from, as the manifest names it.
    pub scenes_source: String,
    pub method: Method,
    pub planner: PlannerSpec,
    pub prompt: std::sync::Arc<PromptTemplate>,
    /// The run directory; created if missing, locked while recording.
    pub out: PathBuf,
    /// Episodes recorded at once (one planner per worker).
    pub jobs: usize,
    /// Keep episodes already in `out` that validate.
    pub resume: bool,
    pub durability: Durability,
    /// The knock-out bound of every episode (metres).
    pub knockout_bound_m: f32,
    /// Record only the first N scenes (before `shard`).
    pub limit: Option<usize>,
    /// Record only this shard of the scenes, by scene id.
    pub shard: Option<Shard>,
}

/// One episode of a run, as `manifest.json` lists it.
#[derive(Debug, Clone, Serialize)]
pub struct ManifestEpisode {
    pub file: String,
    pub episode_id: String,
    pub scene_id: String,
    pub target: String,
    pub level: u8,
    pub success: bool,
    pub termination: cleartrace_schemas::Termination,
    pub steps: u32,
    pub replans: u32,
    pub wall_time_s: f64,
    /// Engine overhead per step (camera, PNG, prompt, parsing, recording), without physics and planner.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub overhead_per_step_s: Option<f64>,
    /// Of it, the observation (camera, PNG encoding) per step.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub observe_per_step_s: Option<f64>,
    /// Of it, the recorder on the loop's thread (file creation, checking and
    /// queueing steps; the encoding runs on the writer thread) per step.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub record_per_step_s: Option<f64>,
}

#[derive(Debug, Serialize)]
struct Manifest<'a> {
    run: String,
    software: cleartrace_schemas::SoftwareInfo,
    method: Method,
    planner: &'a str,
    model: Option<&'a str>,
    scenes: &'a str,
    fault_rate: f64,
    episodes: &'a [ManifestEpisode],
    interrupted: bool,
}

/// What a run recorded.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub out: PathBuf,
    /// Every episode of the run, recorded now or kept, by file name.
    pub episodes: Vec<ManifestEpisode>,
    pub recorded: u32,
    /// Episodes kept by `resume`.
    pub kept: u32,
    /// Scenes the run was given, after `limit` and `shard`.
    pub scenes: usize,
    /// Scenes before `shard`.
    pub scenes_before_shard: usize,
    /// Stopped by `interrupt` before every scene was recorded.
    pub interrupted: bool,
}

impl RunSummary {
    /// `manifest.json` of the run.
    pub fn manifest(&self) -> PathBuf {
        self.out.join("manifest.json")
    }
}

/// The scenes of a scene file or a directory of them, checked: each file
/// a valid scene, each scene id a plain file name unique among them.
pub fn read_scenes(path: &Path) -> Result<Vec<SceneConfig>> {
    let files = crate::files::expand_json_paths(path)?;
    let scenes: Vec<SceneConfig> = files
        .iter()
        .map(|f| cleartrace_sim::bench::read_scene(f))
        .collect::<std::result::Result<_, _>>()?;
    check_scene_ids(&files, &scenes)?;
    Ok(scenes)
}

/// Scene ids name the episode files: each must be a plain file name, and
/// unique in the run. `files[i]` is where `scenes[i]` was read from.
pub fn check_scene_ids(files: &[PathBuf], scenes: &[SceneConfig]) -> Result<()> {
    let mut seen: std::collections::BTreeMap<&str, &Path> = Default::default();
    for (f, s) in files.iter().zip(scenes) {
        if let Err(why) = cleartrace_schemas::check_file_name(&s.scene_id) {
            bail!("{}: scene_id {why}", f.display());
        }
        if let Some(first) = seen.insert(&s.scene_id, f.as_path()) {
            bail!(
                "{}: scene_id {:?} is also the id of {}; scene ids must be unique in a run",
                f.display(),
                s.scene_id,
                first.display()
            );
        }
    }
    Ok(())
}

/// The scenes of a run: `limit`, then `shard`, applied.
pub fn select_scenes(run: &RecordRun) -> Vec<&SceneConfig> {
    let limit = run.limit.unwrap_or(usize::MAX);
    run.scenes
        .iter()
        .take(limit)
        .filter(|s| run.shard.is_none_or(|sh| sh.contains(&s.scene_id)))
        .collect()
}

/// Records `run`: every selected scene once, `jobs` at a time. After each
/// episode the manifest is rewritten; `on_episode` is told of it. When
/// `interrupt` becomes true, the episodes in flight finish and the run stops
/// with `interrupted` set (a later run with `resume` finishes it).
pub fn record_run(
    run: &RecordRun,
    interrupt: &AtomicBool,
    on_episode: &(dyn Fn(&ManifestEpisode) + Sync),
) -> Result<RunSummary> {
    run.planner.build()?; // check the configuration before any work
    let before_shard = run.scenes.len().min(run.limit.unwrap_or(usize::MAX));
    if before_shard == 0 {
        bail!("{}: no scenes", run.scenes_source);
    }
    let scenes = select_scenes(run);
    let out = &run.out;
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    // One process per run directory: two would interleave their writes.
    let _lock = DirLock::acquire(out)?;
    durable::remove_partials(out)?;
    let run_name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let write_manifest = |eps: &[ManifestEpisode], interrupted: bool| -> Result<()> {
        let mut sorted = eps.to_vec();
        sorted.sort_by(|a, b| a.file.cmp(&b.file));
        let m = Manifest {
            run: run_name.clone(),
            software: cleartrace_schemas::SoftwareInfo::default(),
            method: run.method,
            planner: run.planner.choice.as_str(),
            model: run.planner.model.as_deref(),
            scenes: &run.scenes_source,
            fault_rate: run.planner.fault_rate,
            episodes: &sorted,
            interrupted,
        };
        let text = serde_json::to_string_pretty(&m)? + "\n";
        durable::write_atomic(&out.join("manifest.json"), text.as_bytes(), run.durability)?;
        Ok(())
    };

    let jobs = run.jobs.max(1);
    let mut chunks: Vec<Vec<&SceneConfig>> = (0..jobs).map(|_| Vec::new()).collect();
    for (i, s) in scenes.iter().enumerate() {
        chunks[i % jobs].push(s);
    }
    let done: Mutex<Vec<ManifestEpisode>> = Mutex::new(Vec::new());
    let results = cleartrace_record::parallel::map(&chunks, jobs, |chunk| -> Result<(u32, u32)> {
        let mut planner = run.planner.build()?;
        let (mut recorded, mut kept) = (0, 0);
        for scene in chunk {
            if interrupt.load(Ordering::SeqCst) {
                break;
            }
            let entry = match kept_episode(run, scene)? {
                Some(e) => {
                    kept += 1;
                    e
                }
                None => {
                    recorded += 1;
                    record_one(run, &run_name, scene, planner.as_mut())?
                }
            };
            if let Ok(mut d) = done.lock() {
                d.push(entry.clone());
                write_manifest(&d, false)?;
            }
            on_episode(&entry);
        }
        Ok((recorded, kept))
    });
    let (mut recorded, mut kept) = (0, 0);
    for r in results {
        let (a, b) = r?;
        recorded += a;
        kept += b;
    }
    let mut episodes = done.into_inner().unwrap_or_default();
    episodes.sort_by(|a, b| a.file.cmp(&b.file));
    let interrupted = interrupt.load(Ordering::SeqCst) && episodes.len() < scenes.len();
    write_manifest(&episodes, interrupted)?;
    Ok(RunSummary {
        out: out.clone(),
        episodes,
        recorded,
        kept,
        scenes: scenes.len(),
        scenes_before_shard: before_shard,
        interrupted,
    })
}

fn episode_file(run: &RecordRun, scene: &SceneConfig) -> String {
    format!("{}-{}.mcap", scene.scene_id, run.method.as_str())
}

/// With `resume`, the episode of `scene` already in the run, when it validates.
fn kept_episode(run: &RecordRun, scene: &SceneConfig) -> Result<Option<ManifestEpisode>> {
    let file = episode_file(run, scene);
    let path = run.out.join(&file);
    if !(run.resume && path.exists() && cleartrace_record::validate_file(&path).is_valid()) {
        return Ok(None);
    }
    let idx = cleartrace_record::read_index(&path)?;
    let o = idx.index.outcome.context("valid file without outcome")?;
    Ok(Some(ManifestEpisode {
        file,
        episode_id: idx.index.header.episode_id,
        scene_id: scene.scene_id.clone(),
        target: scene.target.name.clone(),
        level: scene.level,
        success: o.succeeded(),
        termination: o.termination,
        steps: o.steps,
        replans: o.replans,
        wall_time_s: o.wall_time_s,
        overhead_per_step_s: None,
        observe_per_step_s: None,
        record_per_step_s: None,
    }))
}

fn record_one(
    run: &RecordRun,
    run_name: &str,
    scene: &SceneConfig,
    planner: &mut dyn cleartrace_replay::source::Planner,
) -> Result<ManifestEpisode> {
    let file = episode_file(run, scene);
    let mut cfg = EngineConfig::new(
        run.method,
        format!("{run_name}/{}-{}", scene.scene_id, run.method.as_str()),
    );
    cfg.created_unix_ns = now_ns();
    cfg.seed = scene.seed.unwrap_or(0);
    cfg.durability = run.durability;
    cfg.sim.table_region_half_m = run.knockout_bound_m;
    cfg.prompt = run.prompt.clone();
    let r = run_episode(scene, planner, &cfg, &run.out.join(&file))
        .with_context(|| format!("episode {}", scene.scene_id))?;
    Ok(ManifestEpisode {
        file,
        episode_id: cfg.episode_id,
        scene_id: scene.scene_id.clone(),
        target: scene.target.name.clone(),
        level: scene.level,
        success: r.outcome.succeeded(),
        termination: r.outcome.termination,
        steps: r.outcome.steps,
        replans: r.outcome.replans,
        wall_time_s: r.outcome.wall_time_s,
        overhead_per_step_s: Some(r.overhead_per_step_s()),
        observe_per_step_s: Some(r.observe_per_step_s()),
        record_per_step_s: Some(r.record_per_step_s()),
    })
}

fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use cleartrace_replay::planners::PlannerChoice;

    fn scene(id: &str) -> SceneConfig {
        let mut s = cleartrace_sim::bench::read_scene(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../fixtures/clutter-bench/mug-l1-00.json")
                .as_path(),
        )
        .unwrap();
        s.scene_id = id.into();
        s
    }

    fn run(out: &Path, scenes: Vec<SceneConfig>) -> RecordRun {
        RecordRun {
            scenes,
            scenes_source: "test".into(),
            method: Method::NoVlm,
            planner: PlannerSpec::new(PlannerChoice::Heuristic),
            prompt: PromptTemplate::builtin(),
            out: out.to_path_buf(),
            jobs: 2,
            resume: false,
            durability: Durability::None,
            knockout_bound_m: 0.25,
            limit: None,
            shard: None,
        }
    }

    /// A run records every scene once and says so in its manifest; run
    /// again with `resume` it keeps them all and records none; an
    /// interrupted run records nothing more and says it was interrupted.
    #[test]
    fn a_run_records_resumes_and_stops_when_interrupted() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        let r = run(&out, vec![scene("a"), scene("b"), scene("c")]);
        let seen = std::sync::atomic::AtomicUsize::new(0);
        let count = |_: &ManifestEpisode| {
            seen.fetch_add(1, Ordering::SeqCst);
        };
        let s = record_run(&r, &AtomicBool::new(false), &count).unwrap();
        assert_eq!((s.recorded, s.kept, s.episodes.len()), (3, 0, 3));
        assert!(!s.interrupted);
        assert_eq!(seen.load(Ordering::SeqCst), 3);
        let files: Vec<&str> = s.episodes.iter().map(|e| e.file.as_str()).collect();
        assert_eq!(files, ["a-no-vlm.mcap", "b-no-vlm.mcap", "c-no-vlm.mcap"]);
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(s.manifest()).unwrap()).unwrap();
        assert_eq!(m["episodes"].as_array().unwrap().len(), 3);
        assert_eq!(m["interrupted"], false);
        assert_eq!(m["planner"], "heuristic");

        let again = RecordRun {
            resume: true,
            ..r.clone()
        };
        let s2 = record_run(&again, &AtomicBool::new(false), &count).unwrap();
        assert_eq!((s2.recorded, s2.kept), (0, 3));

        let out2 = dir.path().join("stopped");
        let stopped = run(&out2, vec![scene("a"), scene("b")]);
        let s3 = record_run(&stopped, &AtomicBool::new(true), &count).unwrap();
        assert!(s3.interrupted && s3.episodes.is_empty());
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(s3.manifest()).unwrap()).unwrap();
        assert_eq!(m["interrupted"], true);
    }

    #[test]
    fn a_run_without_scenes_or_with_a_broken_planner_writes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        let e = record_run(&run(&out, vec![]), &AtomicBool::new(false), &|_| {}).unwrap_err();
        assert_eq!(e.to_string(), "test: no scenes");
        let mut r = run(&out, vec![scene("a")]);
        r.planner = PlannerSpec::new(PlannerChoice::Vlm);
        let e = record_run(&r, &AtomicBool::new(false), &|_| {}).unwrap_err();
        assert!(e.to_string().contains("--vlm-url"), "{e}");
        assert!(!out.exists());
    }
}
