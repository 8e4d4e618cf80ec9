use std::path::{Path, PathBuf};

use cleartrace_schemas::{EpisodeOutcome, Termination};

use crate::durable::{commit_file, Durability};
use crate::error::{RecordError, Result};
use crate::read::read_episode;
use crate::write::RecordOptions;

/// What [`recover`] salvaged.
#[derive(Debug, Clone)]
pub struct RecoverReport {
    pub output: PathBuf,
    pub steps_recovered: u32,
    /// Whether the original outcome was kept (otherwise an `interrupted` outcome was written).
    pub outcome_recovered: bool,
    /// Nothing of the input was lost.
    pub lossless: bool,
    /// What was lost, in words.
    pub losses: Vec<String>,
}

/// Salvages every complete planning step of a truncated or corrupt episode
/// into a new, valid file at `output`.
///
/// The header and the steps are copied as they were read (the same typed
/// content). When the original outcome is gone, an outcome with termination
/// `interrupted` is written so that the file is complete and says honestly
/// that the episode did not finish. Fails when no episode header can be
/// read (nothing to recover).
pub fn recover(input: impl AsRef<Path>, output: impl AsRef<Path>) -> Result<RecoverReport> {
    let (input, output) = (input.as_ref(), output.as_ref());
    if input
        .canonicalize()
        .ok()
        .is_some_and(|i| output.canonicalize().ok() == Some(i))
    {
        return Err(RecordError::Invalid {
            path: output.to_path_buf(),
            message: "output is the input file; write the recovered episode elsewhere".into(),
        });
    }
    let ep = read_episode(input)?;
    let mut losses = Vec::new();
    if let Some(d) = &ep.report.damage {
        losses.push(format!("reading stopped: {d}"));
    }
    for (step, missing) in &ep.report.incomplete_steps {
        losses.push(format!(
            "step {step} was incomplete (no {}) and was dropped",
            missing.join(", ")
        ));
    }
    // Steps must run from 0 without gaps: keep the prefix that does.
    let keep = ep
        .steps
        .iter()
        .enumerate()
        .take_while(|(i, s)| s.step() as usize == *i)
        .count();
    if keep < ep.steps.len() {
        losses.push(format!(
            "steps after step {} were dropped: step {} is missing",
            keep as i64 - 1,
            keep
        ));
    }
    losses.extend(ep.report.problems.iter().map(|p| format!("problem: {p}")));

    let tmp = output.with_extension("mcap.partial");
    // Synced once, before the rename into place.
    let mut rec = match RecordOptions::default()
        .durability(Durability::None)
        .create(&tmp, &ep.header)
    {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    for step in &ep.steps[..keep] {
        if let Err(e) = rec.write_step(step) {
            let _ = rec.abandon();
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    }
    let steps = keep as u32;
    let original = ep.outcome.as_ref().filter(|o| o.steps == steps);
    if ep.outcome.is_some() && original.is_none() {
        losses
            .push("the episode outcome did not match the surviving steps and was replaced".into());
    }
    let outcome = match original {
        Some(o) => o.clone(),
        None => {
            if ep.outcome.is_none() {
                losses.push(
                    "no episode outcome survived; wrote one with termination `interrupted`".into(),
                );
            }
            let last = ep.steps[..keep].last();
            EpisodeOutcome {
                // An interrupted episode did not succeed, unless nobody
                // could tell whether it did.
                success: if ep
                    .header
                    .absent
                    .contains(&cleartrace_schemas::AbsentPart::EpisodeSuccess)
                {
                    None
                } else {
                    Some(false)
                },
                termination: Termination::Interrupted,
                root_cause: None,
                steps,
                replans: 0,
                final_target_lift_m: last.map(|s| s.outcome.target_lift_m).unwrap_or(0.0),
                max_target_lift_m: ep.steps[..keep]
                    .iter()
                    .map(|s| s.outcome.target_lift_m)
                    .fold(0.0, f64::max),
                hold_time_s: 0.0,
                episode_time_s: last
                    .map(|s| s.outcome.t_end_ns as f64 * 1e-9)
                    .unwrap_or(0.0),
                wall_time_s: 0.0,
                message: format!(
                    "recording ended after {steps} complete steps; recovered by cleartrace recover"
                ),
            }
        }
    };
    if let Err(e) = rec.finish(&outcome) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    commit_file(&tmp, output, Durability::Episode)?;
    Ok(RecoverReport {
        output: output.to_path_buf(),
        steps_recovered: steps,
        outcome_recovered: original.is_some(),
        lossless: losses.is_empty(),
        losses,
    })
}
