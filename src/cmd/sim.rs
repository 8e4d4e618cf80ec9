use std::path::PathBuf;

use anyhow::{Context, Result};
use cleartrace_sim::bench::read_scene;
use cleartrace_sim::camera::Camera;
use cleartrace_sim::{SimParams, SimWorld};

use crate::exit;

#[derive(Debug, clap::Args)]
pub struct ViewArgs {
    /// A scene file (Clutter-Bench JSON).
    pub scene: PathBuf,
    /// Output PNG.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Control ticks to simulate before rendering (60 per second).
    #[arg(long, default_value_t = 0)]
    pub ticks: u32,
    /// Also write a larger overhead view next to the output (`NAME.overhead.png`).
    #[arg(long)]
    pub overhead: bool,
}

pub fn view(args: ViewArgs) -> Result<u8> {
    let scene = read_scene(&args.scene)?;
    let mut world = SimWorld::new(&scene, &SimParams::default())?;
    for _ in 0..args.ticks {
        world.step();
    }
    let frame = Camera::front().render(&world);
    let png = cleartrace_record::encode_png_rgb(&frame.rgb, frame.width, frame.height);
    std::fs::write(&args.output, png)
        .with_context(|| format!("{}: cannot write", args.output.display()))?;
    println!(
        "{}: {}x{} front camera view of {}",
        args.output.display(),
        frame.width,
        frame.height,
        scene.scene_id
    );
    if args.overhead {
        let cam = Camera::look_at(384, 384, 50.0, [0.001, 0.0, 0.55], [0.0, 0.0, 0.0]);
        let f = cam.render(&world);
        let path = args.output.with_extension("overhead.png");
        std::fs::write(
            &path,
            cleartrace_record::encode_png_rgb(&f.rgb, f.width, f.height),
        )?;
        println!("{}: {}x{} overhead view", path.display(), f.width, f.height);
    }
    Ok(exit::OK)
}

#[derive(Debug, clap::Args)]
pub struct ValidateArgs {
    /// Random poses per target for the isolated grasp table.
    #[arg(long, default_value_t = 36)]
    pub poses: u32,
    /// Directory of Clutter-Bench scenes for the direct-grasp table.
    #[arg(long, default_value = "fixtures/clutter-bench")]
    pub scenes: PathBuf,
    /// Seed of the random poses.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

fn cell(k: u32, n: u32) -> String {
    let (lo, hi) = cleartrace_replay::replay::wilson(k, n);
    format!(
        "{k}/{n} = {:.2} [{lo:.2}, {hi:.2}]",
        f64::from(k) / f64::from(n.max(1))
    )
}

/// Grasps the target of `scene` directly; (success, feedback code or "ok").
fn direct_grasp(scene: &cleartrace_schemas::SceneConfig) -> Result<(bool, String)> {
    use cleartrace_sim::{RobotConfig, SkillParams};
    let mut world = SimWorld::with_robot(scene, &SimParams::default(), &RobotConfig::default())?;
    let z0 = f64::from(world.pose(world.target().body).translation.z);
    let out = world.execute(
        &cleartrace_schemas::Action::Grasp {},
        &SkillParams::default(),
        z0,
    );
    let code = out
        .feedback
        .error
        .map(|e| e.as_str().to_string())
        .unwrap_or_else(|| "ok".into());
    Ok((out.episode_success, code))
}

pub fn validate(args: ValidateArgs) -> Result<u8> {
    use cleartrace_schemas::{PlanarPose, SceneConfig, SceneObject};
    use cleartrace_sim::{catalog, SplitMix64};
    use std::collections::BTreeMap;
    let paper = [
        ("rubiks_cube", 0.86),
        ("mug", 0.89),
        ("apple", 1.00),
        ("potted_meat_can", 0.83),
        ("pear", 0.72),
        ("mini_soccer_ball", 0.61),
        ("lego_duplo", 0.47),
    ];
    let mut jobs = Vec::new();
    let mut rng = SplitMix64::new(args.seed);
    for (name, _) in paper {
        let spec = catalog::lookup(name).context("catalog")?;
        for _ in 0..args.poses {
            let pose = PlanarPose {
                x_m: rng.range(-0.1, 0.1),
                y_m: rng.range(-0.1, 0.1),
                yaw_rad: rng.range(-std::f64::consts::PI, std::f64::consts::PI),
            };
            jobs.push(SceneConfig {
                benchmark: "isolated".into(),
                scene_id: format!("{name}-isolated"),
                target: SceneObject {
                    name: name.into(),
                    object_id: spec.ycb_id.to_string(),
                    pose,
                    settled: None,
                    geometry: None,
                },
                obstacles: vec![],
                level: 1,
                scene_index: 0,
                seed: None,
            });
        }
    }
    let files = cleartrace_api::files::expand_json_paths(&args.scenes)?;
    let bench: Vec<SceneConfig> = files
        .iter()
        .map(|f| read_scene(f))
        .collect::<std::result::Result<_, _>>()?;
    let all: Vec<&SceneConfig> = jobs.iter().chain(bench.iter()).collect();
    let progress = crate::progress::Progress::new("grasping", all.len() as u64);
    let results = cleartrace_record::parallel::map_all_cores(&all, |s| {
        let r = direct_grasp(s);
        progress.inc();
        r
    });
    progress.finish();
    let results: Vec<(bool, String)> = results.into_iter().collect::<Result<_>>()?;
    let (iso, clutter) = results.split_at(jobs.len());

    println!(
        "## Isolated grasp success ({} random poses per target, x, y in +-10 cm, any yaw)\n",
        args.poses
    );
    println!("| target | cleartrace | paper |\n|---|---|---|");
    let mut codes: BTreeMap<String, u32> = BTreeMap::new();
    for (i, (name, p)) in paper.iter().enumerate() {
        let r = &iso[i * args.poses as usize..(i + 1) * args.poses as usize];
        let k = r.iter().filter(|x| x.0).count() as u32;
        for x in r.iter().filter(|x| !x.0) {
            *codes.entry(x.1.clone()).or_default() += 1;
        }
        println!("| {name} | {} | {:.2} |", cell(k, args.poses), p);
    }
    println!("\nIsolated failures by feedback code: {codes:?}\n");

    println!("## Direct grasping in clutter, no clearing (the paper's GeoGrasp without VLM)\n");
    println!("| level | obstacles | cleartrace | paper |\n|---|---|---|---|");
    let mut by_level: BTreeMap<u8, (u32, u32, BTreeMap<String, u32>)> = BTreeMap::new();
    for (s, r) in bench.iter().zip(clutter) {
        let e = by_level.entry(s.level).or_default();
        e.1 += 1;
        if r.0 {
            e.0 += 1;
        } else {
            *e.2.entry(r.1.clone()).or_default() += 1;
        }
    }
    let paper_levels = [0.77, 0.40, 0.27];
    for (level, (k, n, _)) in &by_level {
        println!(
            "| {level} | {} | {} | {:.2} |",
            [2, 4, 6][usize::from(*level) - 1],
            cell(*k, *n),
            paper_levels[usize::from(*level) - 1]
        );
    }
    println!();
    for (level, (_, _, codes)) in &by_level {
        println!("Level {level} failures by feedback code: {codes:?}");
    }
    let mut by_target: BTreeMap<&str, [(u32, u32); 3]> = BTreeMap::new();
    for (s, r) in bench.iter().zip(clutter) {
        let e = &mut by_target.entry(s.target.name.as_str()).or_default()[usize::from(s.level) - 1];
        e.1 += 1;
        e.0 += u32::from(r.0);
    }
    println!("\n| target | level 1 | level 2 | level 3 |\n|---|---|---|---|");
    for (t, cells) in &by_target {
        println!(
            "| {t} | {} | {} | {} |",
            cells[0].0.to_string() + "/" + &cells[0].1.to_string(),
            cells[1].0.to_string() + "/" + &cells[1].1.to_string(),
            cells[2].0.to_string() + "/" + &cells[2].1.to_string()
        );
    }
    Ok(exit::OK)
}

#[derive(Debug, clap::Args)]
pub struct PerfArgs {
    /// Control ticks to step per scene.
    #[arg(long, default_value_t = 600)]
    pub ticks: u32,
    /// Directory of Clutter-Bench scenes; the level-3 ones are used.
    #[arg(long, default_value = "fixtures/clutter-bench")]
    pub scenes: PathBuf,
    /// Number of level-3 scenes to measure.
    #[arg(long, default_value_t = 10)]
    pub count: usize,
    /// Time the physics of recorded episodes instead: every simulated
    /// episode under this directory is rebuilt and its recorded actions run
    /// again (the skills and the physics, no camera, planner or recorder);
    /// reports physics steps per second and active contacts per step.
    #[arg(long, value_name = "DIR")]
    pub episodes: Option<PathBuf>,
}

/// `sim perf --episodes`: the physics of what episodes do.
fn perf_episodes(dir: &std::path::Path) -> Result<u8> {
    use std::time::Instant;
    let files = cleartrace_api::files::expand_mcap_paths(&[dir.to_path_buf()])?;
    let (mut steps, mut points, mut secs, mut episodes, mut skills) = (0u64, 0u64, 0.0, 0, 0u64);
    let (mut grasp_steps, mut grasp_points, mut grasp_secs) = (0u64, 0u64, 0.0);
    let mut dt = 0.0;
    for f in &files {
        let Ok(ep) = cleartrace_record::read_episode(f) else {
            continue;
        };
        if ep.header.source != cleartrace_schemas::Source::Sim || !ep.header.is_simulable() {
            continue;
        }
        let config = cleartrace_replay::replay::config_of(&ep);
        let scene = cleartrace_replay::replay::scene_of(&ep);
        let mut w = SimWorld::with_robot(&scene, &config.sim, &config.robot)
            .with_context(|| format!("{}: the scene cannot be built", f.display()))?;
        dt = f64::from(config.sim.physics_dt_s);
        let z0 = f64::from(w.pose(w.target().body).translation.z);
        w.count_contacts();
        episodes += 1;
        for s in &ep.steps {
            let Some(action) = &s.action.action else {
                continue;
            };
            let before = w.contacts_counted();
            let t = Instant::now();
            std::hint::black_box(w.execute(action, &config.skills, z0));
            let took = t.elapsed().as_secs_f64();
            let after = w.contacts_counted();
            let (n, c) = (after.0 - before.0, after.1 - before.1);
            secs += took;
            steps += n;
            points += c;
            skills += 1;
            if matches!(action, cleartrace_schemas::Action::Grasp {}) {
                grasp_steps += n;
                grasp_points += c;
                grasp_secs += took;
            }
        }
    }
    anyhow::ensure!(
        steps > 0,
        "{}: no simulated episode with executed actions",
        dir.display()
    );
    let line = |what: &str, n: u64, c: u64, s: f64| {
        println!(
            "  {what:<9} {:.0} steps/s ({:.1} us/step), real-time factor {:.0}x, {:.1} active contacts per step",
            n as f64 / s,
            s / n as f64 * 1e6,
            n as f64 * dt / s,
            c as f64 / n as f64
        )
    };
    println!(
        "sim perf: the recorded actions of {episodes} episodes ({skills} skills, {steps} physics steps), one thread"
    );
    line("all", steps, points, secs);
    if grasp_steps > 0 {
        line("grasps", grasp_steps, grasp_points, grasp_secs);
    }
    Ok(exit::OK)
}

pub fn perf(args: PerfArgs) -> Result<u8> {
    use cleartrace_sim::RobotConfig;
    use std::time::Instant;
    if let Some(dir) = &args.episodes {
        return perf_episodes(dir);
    }
    let files = cleartrace_api::files::expand_json_paths(&args.scenes)?;
    let scenes: Vec<_> = files
        .iter()
        .filter_map(|f| read_scene(f).ok())
        .filter(|s| s.level == 3)
        .take(args.count)
        .collect();
    anyhow::ensure!(
        !scenes.is_empty(),
        "no level-3 scenes in {}",
        args.scenes.display()
    );
    let params = SimParams::default();
    let (mut steps, mut secs, mut frames, mut frame_secs) = (0u64, 0.0, 0u64, 0.0);
    let mut bodies = 0;
    for s in &scenes {
        let mut w = SimWorld::with_robot(s, &params, &RobotConfig::default())?;
        bodies = w.physics().bodies.len();
        // Close the hand and sweep the arm so that the fingers' joints and contacts are live.
        let t = Instant::now();
        for i in 0..args.ticks {
            if let Some((r, _)) = w.robot_mut() {
                let mut q = r.arm_q();
                q[0] = 0.3 * (f64::from(i) * 0.01).sin();
                r.set_arm_target(q);
            }
            w.step();
        }
        secs += t.elapsed().as_secs_f64();
        steps += u64::from(args.ticks) * u64::from(params.substeps);
        let cam = Camera::front();
        let t = Instant::now();
        for _ in 0..20 {
            std::hint::black_box(cam.render(&w));
        }
        frame_secs += t.elapsed().as_secs_f64();
        frames += 20;
    }
    let sim_s = steps as f64 * f64::from(params.physics_dt_s);
    println!(
        "sim perf: {} level-3 scenes with the robot ({bodies} bodies), one thread",
        scenes.len()
    );
    println!(
        "  physics   {:.0} steps/s ({:.1} us/step), real-time factor {:.0}x",
        steps as f64 / secs,
        secs / steps as f64 * 1e6,
        sim_s / secs
    );
    println!(
        "  camera    {:.2} ms per 128x128 frame (RGB + depth + segmentation)",
        frame_secs / frames as f64 * 1e3
    );
    Ok(exit::OK)
}
