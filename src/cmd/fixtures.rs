//! `cleartrace fixtures format`: the small synthetic episodes that the format
//! tests and the interop checks run on.

use std::path::Path;

use anyhow::{Context, Result};
use cleartrace_record::synth::{self, SynthSpec};
use cleartrace_record::RecordOptions;
use cleartrace_schemas::ingest::{IngestImage, IngestLine, IngestPrompt, IngestStep};
use cleartrace_schemas::{ImageFormat, Source};

use crate::exit;

fn spec(id: &str) -> SynthSpec {
    SynthSpec {
        episode_id: id.into(),
        steps: 4,
        objects: 5,
        samples_per_step: 40,
        ..Default::default()
    }
}

fn write(path: &Path, spec: &SynthSpec) -> Result<()> {
    let (header, steps, outcome) = synth::episode(spec);
    let mut rec = RecordOptions::default().create(path, &header)?;
    for s in &steps {
        rec.write_step(s)?;
    }
    rec.finish(&outcome)?;
    Ok(())
}

pub fn run(out: &Path) -> Result<u8> {
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    write(
        &out.join("success.mcap"),
        &SynthSpec {
            seed: 11,
            ..spec("format-success")
        },
    )?;
    write(
        &out.join("failure.mcap"),
        &SynthSpec {
            seed: 12,
            success: false,
            ..spec("format-failure")
        },
    )?;
    write(
        &out.join("parse-error.mcap"),
        &SynthSpec {
            seed: 13,
            invalid_reply_at: Some(1),
            ..spec("format-parse-error")
        },
    )?;

    // A recorder killed in the middle of step 3: steps 0-2 were flushed,
    // half of step 3's chunk reached the disk.
    let truncated_spec = SynthSpec {
        seed: 14,
        ..spec("format-truncated")
    };
    let (header, steps, _) = synth::episode(&truncated_spec);
    let path = out.join("truncated.mcap");
    let mut rec = RecordOptions::default().create(&path, &header)?;
    for s in &steps[..3] {
        rec.write_step(s)?;
    }
    std::mem::forget(rec); // as if killed: no finish, no summary
    let flushed = std::fs::read(&path)?;
    let full_path = out.join("truncated.full.tmp");
    write(&full_path, &truncated_spec)?;
    let full = std::fs::read(&full_path)?;
    std::fs::remove_file(&full_path)?;
    let cut = (flushed.len() + 1500).min(full.len() - 1);
    std::fs::write(&path, &full[..cut])?;

    // An ingest log: what a real-robot stack in any language would write.
    let ingest_dir = out.join("ingest");
    let images = ingest_dir.join("images");
    std::fs::create_dir_all(&images)?;
    let (mut header, steps, outcome) = synth::episode(&SynthSpec {
        seed: 15,
        ..spec("format-ingest")
    });
    header.source = Source::Real;
    let mut lines = vec![serde_json::to_string(&IngestLine::Header(Box::new(
        header,
    )))?];
    for s in steps {
        let name = format!("step-{:03}.png", s.step());
        std::fs::write(images.join(&name), &s.image.data)?;
        let line = IngestStep {
            step: s.step(),
            t_ns: s.observation.t_ns,
            t_end_ns: s.outcome.t_end_ns,
            image: Some(IngestImage {
                format: ImageFormat::Png,
                path: Some(name),
                base64: None,
                width: None,
                height: None,
            }),
            depth: None,
            camera: Some(s.observation.camera),
            objects: Some(s.observation.objects),
            prompt: IngestPrompt {
                template_version: s.prompt.template_version,
                messages: s.prompt.messages,
            },
            vlm: s.vlm,
            action: s.action.action,
            reason: s.action.reason,
            error: s.action.error,
            warnings: s.action.warnings,
            control_rate_hz: s.trajectory.control_rate_hz,
            samples: s.trajectory.samples,
            feedback: s.outcome.feedback,
            target_lift_m: s.outcome.target_lift_m,
            knocked_out: s.outcome.knocked_out,
            objects_after: s.outcome.objects_after,
        };
        lines.push(serde_json::to_string(&IngestLine::Step(Box::new(line)))?);
    }
    lines.push(serde_json::to_string(&IngestLine::Outcome(Box::new(
        outcome,
    )))?);
    std::fs::write(ingest_dir.join("episode.jsonl"), lines.join("\n") + "\n")?;
    println!("wrote format fixtures to {}", out.display());
    Ok(exit::OK)
}

pub fn synth_record(out: &Path, steps: u32, seed: u64, pause_ms: u64) -> Result<u8> {
    use std::io::Write as _;
    let (header, records, outcome) = synth::episode(&SynthSpec::streaming(steps, seed));
    let mut rec = RecordOptions::default().create(out, &header)?;
    let mut stdout = std::io::stdout().lock();
    for s in &records {
        rec.write_step(s)?;
        writeln!(stdout, "flushed {}", s.step())?;
        stdout.flush()?;
        if pause_ms > 0 {
            std::thread::sleep(std::time::Duration::from_millis(pause_ms));
        }
    }
    rec.finish(&outcome)?;
    writeln!(stdout, "finished")?;
    Ok(exit::OK)
}

/// The golden episodes of the regression suite.
pub fn episodes(out: &Path) -> Result<u8> {
    use cleartrace_replay::heuristic::Heuristic;
    use cleartrace_replay::source::{FaultInjection, Planner, Scripted};
    use cleartrace_schemas::Method;
    let targets = [
        "apple",
        "rubiks_cube",
        "potted_meat_can",
        "pear",
        "mug",
        "lego_duplo",
        "mini_soccer_ball",
    ];
    let methods = [Method::Full, Method::NoReplan, Method::NoVlm];
    // (scene id, method, index in the file name, the planner's maker).
    type Pending = (
        String,
        Method,
        u32,
        Box<dyn Fn() -> Box<dyn Planner> + Sync>,
    );
    let mut jobs: Vec<Pending> = Vec::new();
    for (ti, t) in targets.iter().enumerate() {
        for level in 1..=3u32 {
            let m = methods[(ti + level as usize) % 3];
            jobs.push((
                format!("{t}-l{level}-00"),
                m,
                0,
                Box::new(|| Box::new(Heuristic::new())),
            ));
        }
    }
    for (scene, idx) in [
        ("mug-l2-04", 1),
        ("rubiks_cube-l2-01", 2),
        ("apple-l1-04", 3),
        ("pear-l2-06", 4),
        ("potted_meat_can-l1-03", 5),
    ] {
        jobs.push((
            scene.into(),
            Method::Full,
            idx,
            Box::new(|| Box::new(Heuristic::new())),
        ));
    }
    // Longer episodes and failure kinds the runs above do not cover.
    jobs.push((
        "apple-l1-00".into(),
        Method::Full,
        6,
        Box::new(|| Box::new(Heuristic::new())),
    )); // the target lifted, dropped and knocked out
    jobs.push((
        "lego_duplo-l2-06".into(),
        Method::Full,
        7,
        Box::new(|| Box::new(Heuristic::new())),
    )); // a recovery over five steps: strokes, two of them stuck, then the pinch
    jobs.push((
        "pear-l1-00".into(),
        Method::Full,
        8,
        Box::new(|| {
            Box::new(Scripted::new(vec![
                "{".into(),
                "[]".into(),
                "grasp".into(),
                r#"{"action": "fly"}"#.into(),
                "null".into(),
            ]))
        }),
    )); // planner format failure
    jobs.push((
        "rubiks_cube-l3-02".into(),
        Method::Full,
        9,
        Box::new(|| Box::new(Heuristic::new())),
    )); // the replan budget spent
    jobs.push((
        "apple-l3-02".into(),
        Method::Full,
        10,
        Box::new(|| Box::new(FaultInjection::new(Box::new(Heuristic::new()), 0.5, 3))),
    ));
    jobs.push((
        "mug-l3-05".into(),
        Method::Full,
        11,
        Box::new(|| Box::new(FaultInjection::new(Box::new(Heuristic::new()), 0.3, 7))),
    ));
    jobs.push((
        "rubiks_cube-l1-00".into(),
        Method::Full,
        12,
        Box::new(|| {
            Box::new(Scripted::new(vec![
                "I think the cube is clear.".into(),
                r#"{"action": "push", "args": {"side": "left", "dist_m": 3.0}, "reason": "far"}"#
                    .into(),
                "```json\n{\"action\": \"pick\", \"args\": {}, \"reason\": \"clear now\"}\n```"
                    .into(),
            ]))
        }),
    ));
    jobs.push((
        "lego_duplo-l1-00".into(),
        Method::Full,
        13,
        Box::new(|| {
            Box::new(Scripted::new(vec![
                r#"{"action": "move_to", "args": {"name": "banana"}}"#.into(),
                r#"{"action": "push", "args": {"side": "left", "dist_m": 0.05}, "reason": "try"}"#
                    .into(),
            ]))
        }),
    ));
    let jobs = jobs
        .into_iter()
        .map(|(scene, method, idx, make)| Job {
            name: format!("{idx:02}-{scene}-{}", method.as_str()),
            scene,
            method,
            max_steps: None,
            make,
        })
        .collect::<Vec<_>>();
    record_jobs(out, "golden", &jobs)
}

type MakePlanner = Box<dyn Fn() -> Box<dyn cleartrace_replay::source::Planner> + Sync>;

/// One episode of a fixture set: a Clutter-Bench scene, a method and a planner.
struct Job {
    name: String,
    scene: String,
    method: cleartrace_schemas::Method,
    /// A planning-step budget other than the paper's 40.
    max_steps: Option<u32>,
    make: MakePlanner,
}

/// Records the jobs on all cores into `out/NAME.mcap`, deterministically
/// (a fixed creation time, episode ids `PREFIX/NAME`).
fn record_jobs(out: &Path, prefix: &str, jobs: &[Job]) -> Result<u8> {
    use cleartrace_replay::engine::{run_episode, EngineConfig};
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create", out.display()))?;
    let scenes = Path::new("fixtures/clutter-bench");
    let results = cleartrace_record::parallel::map_all_cores(jobs, |job| -> Result<String> {
        let s = cleartrace_sim::bench::read_scene(&scenes.join(format!("{}.json", job.scene)))?;
        let mut planner = (job.make)();
        let mut cfg = EngineConfig::new(job.method, format!("{prefix}/{}", job.name));
        cfg.created_unix_ns = synth::SYNTH_CREATED_UNIX_NS;
        if let Some(n) = job.max_steps {
            cfg.max_steps = n;
        }
        let path = out.join(format!("{}.mcap", job.name));
        let r = run_episode(&s, planner.as_mut(), &cfg, &path)?;
        Ok(format!(
            "{}: {:?} after {} steps",
            job.name, r.outcome.termination, r.outcome.steps
        ))
    });
    for r in results {
        println!("{}", r?);
    }
    Ok(exit::OK)
}

/// The episodes of the taxonomy's labelled set (`fixtures/taxonomy/`)
/// beside the golden ones: Clutter-Bench scenes with the heuristic planner,
/// drawn from a bench run so that every root cause and detail the
/// simulation produces is represented, and one scripted oscillation.
pub const TAXONOMY_EPISODES: [(&str, &str); 41] = [
    ("potted_meat_can-l1-05", "no-replan"),
    ("rubiks_cube-l3-00", "no-vlm"),
    ("mug-l1-01", "no-vlm"),
    ("pear-l2-08", "full"),
    ("potted_meat_can-l1-07", "full"),
    ("lego_duplo-l3-06", "no-vlm"),
    ("lego_duplo-l3-00", "no-replan"),
    ("lego_duplo-l3-03", "no-replan"),
    ("lego_duplo-l2-07", "no-replan"),
    ("apple-l3-01", "no-replan"),
    ("lego_duplo-l1-00", "full"),
    ("pear-l3-04", "no-vlm"),
    ("lego_duplo-l1-02", "no-replan"),
    ("lego_duplo-l1-01", "no-vlm"),
    ("potted_meat_can-l3-09", "no-vlm"),
    ("lego_duplo-l1-00", "no-replan"),
    ("pear-l3-02", "no-vlm"),
    ("potted_meat_can-l3-07", "no-replan"),
    ("rubiks_cube-l3-02", "no-vlm"),
    ("lego_duplo-l3-04", "no-vlm"),
    ("lego_duplo-l3-03", "full"),
    ("pear-l3-05", "full"),
    ("pear-l2-02", "full"),
    ("lego_duplo-l3-06", "full"),
    ("mug-l3-03", "full"),
    ("lego_duplo-l2-01", "full"),
    ("lego_duplo-l3-09", "no-vlm"),
    ("pear-l3-00", "full"),
    ("rubiks_cube-l3-01", "no-vlm"),
    ("mug-l2-00", "no-vlm"),
    ("mug-l3-07", "full"),
    ("potted_meat_can-l3-05", "no-vlm"),
    ("lego_duplo-l1-06", "no-replan"),
    ("lego_duplo-l1-05", "no-replan"),
    ("pear-l3-05", "no-vlm"),
    ("lego_duplo-l1-08", "no-vlm"),
    ("lego_duplo-l1-07", "full"),
    ("apple-l2-02", "no-replan"),
    ("apple-l1-06", "full"),
    ("pear-l1-08", "full"),
    ("pear-l1-06", "full"),
];

/// `cleartrace fixtures taxonomy`: the labelled set's own episodes.
pub fn taxonomy(out: &Path) -> Result<u8> {
    use cleartrace_replay::heuristic::Heuristic;
    use cleartrace_replay::source::Scripted;
    let mut jobs: Vec<Job> = TAXONOMY_EPISODES
        .iter()
        .map(|(scene, method)| -> Result<Job> {
            Ok(Job {
                name: format!("{scene}-{method}"),
                scene: scene.to_string(),
                method: cleartrace_schemas::Method::ALL
                    .into_iter()
                    .find(|m| m.as_str() == *method)
                    .with_context(|| format!("unknown method {method}"))?,
                max_steps: None,
                make: Box::new(|| Box::new(Heuristic::new())),
            })
        })
        .collect::<Result<_>>()?;
    // No grasp at all: the same small lift, again and again, until a short budget ends.
    jobs.push(Job {
        name: "rubiks_cube-l1-03-full-scripted-oscillation".into(),
        scene: "rubiks_cube-l1-03".into(),
        method: cleartrace_schemas::Method::Full,
        max_steps: Some(5),
        make: Box::new(|| {
            Box::new(Scripted::new(vec![
                r#"{"action": "lift", "args": {"height_m": 0.02}, "reason": "look again"}"#
                    .into();
                5
            ]))
        }),
    });
    record_jobs(out, "taxonomy", &jobs)
}
