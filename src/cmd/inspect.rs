use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Result;
use cleartrace_record::{read_index, IndexRead};
use serde_json::json;

use crate::exit;
use cleartrace_api::files::{expand_mcap_paths, human_bytes};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Episode files, or directories searched recursively for `*.mcap`.
    #[arg(required = true)]
    pub paths: Vec<PathBuf>,
    /// Print one JSON object per file, as a JSON array.
    #[arg(long)]
    pub json: bool,
    /// Leave out the per-step lines.
    #[arg(long)]
    pub no_steps: bool,
    /// Print what the recording measured, step by step, as plain text: the
    /// scene, each action and reason, the skill's feedback and every 0.2 s
    /// the hand's height, the target's rise, fingers on the target, hand
    /// links pressing obstacles and obstacles displaced. It holds no
    /// conclusion of the taxonomy, for judging an episode by hand.
    #[arg(long, conflicts_with_all = ["json", "no_steps"])]
    pub digest: bool,
}

pub fn run(args: Args) -> Result<u8> {
    let files = expand_mcap_paths(&args.paths)?;
    if args.digest {
        return digest(&files);
    }
    let mut json_out = Vec::new();
    let mut failures = 0;
    for f in &files {
        match read_index(f) {
            Ok(read) => {
                if args.json {
                    json_out.push(cleartrace_api::inspect_json(f, &read));
                } else {
                    print!("{}", table(f, &read, !args.no_steps));
                }
            }
            Err(e) => {
                failures += 1;
                if args.json {
                    json_out.push(json!({"path": f, "error": e.to_string()}));
                } else {
                    println!("{}\n  error: {e}\n", f.display());
                }
            }
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&json_out)?);
    }
    Ok(if failures > 0 {
        exit::FAILURE
    } else {
        exit::OK
    })
}

/// The name a value has in the JSON format (`scripted`, `step_budget`).
fn name<T: serde::Serialize>(v: &T) -> String {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::String(s)) => s,
        _ => "?".into(),
    }
}

fn table(path: &std::path::Path, read: &IndexRead, steps: bool) -> String {
    let h = &read.index.header;
    let mut s = String::new();
    let _ = writeln!(s, "{}", path.display());
    let _ = writeln!(s, "  episode   {}", h.episode_id);
    let _ = writeln!(
        s,
        "  method    {} ({} planner{}), source {}",
        h.method.as_str(),
        name(&h.planner.kind),
        h.planner
            .request
            .model
            .as_deref()
            .map(|m| format!(", model {m}"))
            .unwrap_or_default(),
        name(&h.source)
    );
    let _ = writeln!(
        s,
        "  scene     {}: target {}, level {}, scene {}, {} obstacles",
        h.scene.scene_id,
        h.scene.target.name,
        h.scene.level,
        h.scene.scene_index,
        h.scene.obstacles.len()
    );
    let _ = writeln!(
        s,
        "  file      {}, {} messages, {:.1} s episode time{}",
        human_bytes(read.file_bytes),
        read.messages,
        cleartrace_api::duration_s(read),
        match read.full_read_reason {
            Some(why) => format!(" ({why}: read in full)"),
            None => String::new(),
        }
    );
    if let Some(d) = &read.damage {
        let _ = writeln!(s, "  DAMAGED   {d}");
    }
    match &read.index.outcome {
        Some(o) => {
            let h = &read.index.header;
            // What the recorder could not measure is said so, not printed as 0.
            let lift = if h
                .absent
                .contains(&cleartrace_schemas::AbsentPart::TargetLift)
            {
                "lift not measured".to_string()
            } else {
                format!(
                    "lift {:.3} m (max {:.3})",
                    o.final_target_lift_m, o.max_target_lift_m
                )
            };
            let held = if h
                .absent
                .contains(&cleartrace_schemas::AbsentPart::Trajectory)
                && h.source == cleartrace_schemas::Source::External
            {
                "hold not measured".to_string()
            } else {
                format!("held {:.2} s", o.hold_time_s)
            };
            let _ = writeln!(
                s,
                "  outcome   {}, termination {} after {} steps, {} replans; {lift}, {held}",
                match o.success {
                    Some(true) => "SUCCESS",
                    Some(false) => "FAILURE",
                    None => "SUCCESS UNKNOWN (no rule told)",
                },
                name(&o.termination),
                o.steps,
                o.replans,
            );
            // The root cause is the taxonomy's (`analyze export`); a 1.0
            // recorder wrote its own guess, shown as such.
            if let Some(rc) = o.root_cause {
                let _ = writeln!(
                    s,
                    "  recorder's cause (format 1.0) {}; the taxonomy's root cause is in `analyze export`",
                    name(&rc)
                );
            }
        }
        None => {
            let _ = writeln!(s, "  outcome   none (the recording was not finished)");
        }
    }
    if steps && !read.index.steps.is_empty() {
        let _ = writeln!(s, "  steps");
        for st in &read.index.steps {
            let _ = writeln!(
                s,
                "    {:>3}  {:<28} {}{}",
                st.step,
                st.action,
                if st.success { "ok" } else { "failed" },
                st.error
                    .map(|e| format!(" ({})", e.as_str()))
                    .unwrap_or_default()
            );
        }
    }
    s.push('\n');
    s
}

/// `--digest`: every file's digest in turn; a file that cannot be read is
/// named on stderr and makes the exit code 1.
fn digest(files: &[PathBuf]) -> Result<u8> {
    let mut failures = 0;
    for (i, f) in files.iter().enumerate() {
        match cleartrace_record::read_episode(f) {
            Ok(ep) => {
                if i > 0 {
                    println!();
                }
                print!(
                    "{}",
                    cleartrace_analyze::digest::digest(&ep, &f.display().to_string())
                );
            }
            Err(e) => {
                failures += 1;
                eprintln!("error: {}: {e}", f.display());
            }
        }
    }
    Ok(if failures > 0 {
        exit::FAILURE
    } else {
        exit::OK
    })
}
