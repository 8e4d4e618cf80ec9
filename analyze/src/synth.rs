//! Synthetic datasets of any size, for the analysis benchmark: rows with the
//! shapes and rates of real Clutter-Bench runs (7 targets, 3 levels, 3
//! methods, paired scenes), written through the same [`DatasetWriter`] as
//! an export. Deterministic for a seed. Not physics: the rows are drawn, not
//! simulated.

use std::path::Path;

use cleartrace_record::synth::Rng;

use crate::dataset::{DatasetManifest, DatasetWriter};
use crate::error::Result;
use crate::rows::{EpisodeRow, StepRow};
use crate::taxonomy::{TaxonomyConfig, ROOT_CAUSES};

const TARGETS: [&str; 7] = [
    "rubiks_cube",
    "mug",
    "apple",
    "potted_meat_can",
    "pear",
    "mini_soccer_ball",
    "lego_duplo",
];
const METHODS: [&str; 3] = ["full", "no-replan", "no-vlm"];
const ACTIONS: [&str; 6] = ["push", "pull", "move_to", "lower", "grasp", "lift"];
const FEEDBACK: [&str; 5] = [
    "stuck_detected",
    "collision_detected",
    "target_not_reached",
    "grasp_failed",
    "gripper_slip",
];

/// Writes a synthetic dataset of `episodes` episodes averaging
/// `mean_steps` planning steps, split into `runs` runs. Scenes repeat
/// across methods so that the paired tests have pairs.
pub fn write(
    out: &Path,
    episodes: u64,
    mean_steps: u32,
    runs: u32,
    seed: u64,
    on_episode: impl FnMut(),
) -> Result<DatasetManifest> {
    write_scaled(out, episodes, mean_steps, runs, seed, 1.0, on_episode)
}

/// [`write`] with every method's success probability multiplied by
/// `success_scale`: a candidate with a known regression, for diffs.
pub fn write_scaled(
    out: &Path,
    episodes: u64,
    mean_steps: u32,
    runs: u32,
    seed: u64,
    success_scale: f64,
    mut on_episode: impl FnMut(),
) -> Result<DatasetManifest> {
    let mut w = DatasetWriter::create(out, TaxonomyConfig::default())?;
    let mut rng = Rng(seed);
    let runs = u64::from(runs.max(1));
    let per_run = episodes.div_ceil(runs);
    let mut made = 0u64;
    for r in 0..runs {
        w.begin_run(&format!("synthetic-{r:02}"))?;
        let mut i = 0u64;
        while i < per_run && made < episodes {
            let scene_index = i / 3;
            let method = METHODS[(i % 3) as usize];
            let target = TARGETS[(scene_index % 7) as usize];
            let level = (scene_index / 7 % 3) as i32 + 1;
            let scene = format!("{target}-l{level}-{:05}", scene_index / 21);
            let (e, s) = episode(
                &mut rng,
                r,
                i,
                method,
                target,
                level,
                &scene,
                mean_steps,
                success_scale,
            );
            w.push(e, s)?;
            on_episode();
            i += 1;
            made += 1;
        }
    }
    w.finish()
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn episode(
    rng: &mut Rng,
    run: u64,
    i: u64,
    method: &str,
    target: &str,
    level: i32,
    scene: &str,
    mean_steps: u32,
    scale: f64,
) -> (EpisodeRow, Vec<StepRow>) {
    let p_success = match (method, level) {
        ("full", l) => 0.9 - 0.15 * f64::from(l - 1),
        ("no-replan", l) => 0.8 - 0.2 * f64::from(l - 1),
        (_, l) => 0.77 - 0.25 * f64::from(l - 1),
    };
    let success = rng.unit() < p_success * scale;
    let vlm = method != "no-vlm";
    let n_steps = (1 + rng.below((2 * mean_steps.max(1)) as usize - 1)) as i32;
    let id = format!("syn-{run:02}-{i:07}");
    let mut steps = Vec::with_capacity(n_steps as usize);
    let mut first_failure = None;
    for k in 0..n_steps {
        let invalid = vlm && rng.unit() < 0.03;
        let action = (!invalid).then(|| ACTIONS[rng.below(ACTIONS.len())].to_string());
        let ok = !invalid && (success && k == n_steps - 1 || rng.unit() < 0.8);
        if !ok && first_failure.is_none() {
            first_failure = Some(k);
        }
        let feedback_code =
            (!ok && !invalid).then(|| FEEDBACK[rng.below(FEEDBACK.len())].to_string());
        let mut labels = Vec::new();
        if invalid {
            labels.push(
                if rng.unit() < 0.5 {
                    "invalid_json"
                } else {
                    "invalid_schema"
                }
                .to_string(),
            );
        }
        if let Some(c) = &feedback_code {
            labels.push(c.clone());
        }
        if action
            .as_deref()
            .is_some_and(|a| a == "push" || a == "pull")
            && rng.unit() < 0.3
        {
            labels.push("ineffective_clearing".into());
        }
        let latency = if vlm { 0.2 + 2.0 * rng.unit() } else { 0.0 };
        let tokens = vlm.then(|| 900 + rng.below(400) as i64);
        steps.push(StepRow {
            episode_id: id.clone(),
            method: method.into(),
            target: Some(target.into()),
            level: Some(level),
            scene: scene.into(),
            step: k,
            args: action.as_ref().map(|_| "{}".to_string()),
            action,
            valid: !invalid,
            error_code: invalid.then(|| "invalid_json".to_string()),
            server_code: None,
            feedback_code,
            success: ok,
            labels,
            target_displacement_m: Some(0.01 * rng.unit()),
            obstacle_displacement_m: Some(0.05 * rng.unit()),
            obstacle_rise_m: Some(0.0),
            clearance_before_m: Some(0.05 * rng.unit()),
            clearance_after_m: Some(0.06 * rng.unit()),
            target_lift_m: Some(0.0),
            finger_contacts_max: Some(rng.below(4) as i32),
            knocked_out: Vec::new(),
            max_target_lift_m: Some(0.0),
            obstacle_contact_ticks: Some(0),
            contacted_obstacles: Vec::new(),
            knockout_object: None,
            knockout_onset_s: None,
            knockout_phase: None,
            knockout_mover: None,
            knockout_mover_name: None,
            knockout_force_n: None,
            knockout_target_state: None,
            lift_kind: None,
            vlm_called: vlm,
            latency_s: Some(latency),
            prompt_tokens: tokens.map(|t| t - 60),
            completion_tokens: tokens.map(|_| 60),
            total_tokens: tokens,
            cache: if vlm { "hit" } else { "bypass" }.into(),
            response_source: if vlm { "cache" } else { "none" }.into(),
            duration_s: 2.0 * rng.unit(),
        });
    }
    let lat: Vec<f64> = steps
        .iter()
        .filter(|s| s.vlm_called)
        .filter_map(|s| s.latency_s)
        .collect();
    let root_cause =
        (!success).then(|| ROOT_CAUSES[1 + rng.below(ROOT_CAUSES.len() - 1)].to_string());
    let row = EpisodeRow {
        episode_id: id,
        file: format!("{scene}-{method}.mcap"),
        method: method.into(),
        planner: if vlm { "vlm" } else { "none" }.into(),
        model: vlm.then(|| "synthetic".to_string()),
        target: Some(target.into()),
        level: Some(level),
        scene: scene.into(),
        source: "sim".into(),
        lineage: None,
        complete: true,
        success: Some(success),
        termination: Some(if success { "success" } else { "step_budget" }.into()),
        root_cause,
        root_cause_detail: None,
        planner_finding: None,
        steps: n_steps,
        replans: steps.iter().filter(|s| !s.success).count() as i32,
        clearing_actions: steps.iter().filter(|s| s.is_clearing()).count() as i32,
        grasp_attempts: steps.iter().filter(|s| s.is_grasp()).count() as i32,
        invalid_replies: steps.iter().filter(|s| !s.valid).count() as i32,
        first_failure_step: first_failure,
        max_lift_m: Some(if success { 0.16 } else { 0.1 * rng.unit() }),
        hold_time_s: Some(if success { 2.0 } else { 0.0 }),
        episode_time_s: steps.iter().map(|s| s.duration_s).sum(),
        vlm_calls: lat.len() as i32,
        vlm_latency_total_s: lat.iter().sum(),
        vlm_latency_median_s: lat.first().copied(),
        vlm_latency_max_s: lat.iter().copied().reduce(f64::max),
        prompt_tokens: steps.iter().filter_map(|s| s.prompt_tokens).sum(),
        completion_tokens: steps.iter().filter_map(|s| s.completion_tokens).sum(),
        total_tokens: steps.iter().filter_map(|s| s.total_tokens).sum(),
        cache_hits: steps.iter().filter(|s| s.cache == "hit").count() as i32,
        wall_time_s: 1.0,
    };
    (row, steps)
}
