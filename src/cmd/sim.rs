use std::path::PathBuf;

use anyhow::{Context, Result};
use cleartrace_sim::bench::read_scene;
use cleartrace_sim::camera::Camera;
use cleartrace_sim::{SimParams, SimWorld};

use crate::cli::exit;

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
    std::fs::write(&args.output, png).with_context(|| format!("{}: cannot write", args.output.display()))?;
    println!("{}: {}x{} front camera view of {}", args.output.display(), frame.width, frame.height, scene.scene_id);
    if args.overhead {
        let cam = Camera::look_at(384, 384, 50.0, rapier3d::prelude::Vector::new(0.001, 0.0, 0.55), rapier3d::prelude::Vector::ZERO);
        let f = cam.render(&world);
        let path = args.output.with_extension("overhead.png");
        std::fs::write(&path, cleartrace_record::encode_png_rgb(&f.rgb, f.width, f.height))?;
        println!("{}: {}x{} overhead view", path.display(), f.width, f.height);
    }
    Ok(exit::OK)
}
