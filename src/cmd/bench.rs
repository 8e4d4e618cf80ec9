use std::path::PathBuf;

use anyhow::{Context, Result};
use cleartrace_sim::bench::{self, Manifest, ManifestEntry, Protocol};
use cleartrace_sim::SimParams;

use crate::cli::exit;
use crate::cmd::validate::parallel_map;
use crate::progress::Progress;

#[derive(Debug, clap::Args)]
pub struct GenerateArgs {
    /// Output directory (one JSON file per scene and manifest.json).
    #[arg(long, default_value = "fixtures/clutter-bench")]
    pub out: PathBuf,
    /// Benchmark seed; every scene's seed is derived from it and the scene's cell.
    #[arg(long, default_value_t = 2026)]
    pub seed: u64,
    /// Scenes per (target, level) cell.
    #[arg(long, default_value_t = 10)]
    pub scenes_per_cell: u32,
}

pub fn generate(args: GenerateArgs) -> Result<u8> {
    let protocol = Protocol { scenes_per_cell: args.scenes_per_cell, ..Protocol::default() };
    let params = SimParams::default();
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}: cannot create", args.out.display()))?;
    let cells = bench::cells(&protocol);
    let progress = Progress::new("generating scenes", cells.len() as u64);
    let results = parallel_map(&cells, |(target, level, index)| {
        let r = bench::generate_scene(target, *level, *index, args.seed, &protocol, &params);
        progress.inc();
        r
    });
    progress.finish();
    let mut entries = Vec::new();
    for ((target, level, index), r) in cells.iter().zip(results) {
        let (scene, attempts) = r?;
        let file = format!("{}.json", scene.scene_id);
        let text = serde_json::to_string_pretty(&scene)? + "\n";
        std::fs::write(args.out.join(&file), text).with_context(|| format!("{}: cannot write", args.out.join(&file).display()))?;
        entries.push(ManifestEntry {
            file,
            scene_id: scene.scene_id.clone(),
            target: target.to_string(),
            level: *level,
            obstacles: scene.obstacles.len(),
            scene_index: *index,
            seed: scene.seed.unwrap_or_default(),
            attempts,
        });
    }
    let manifest = Manifest { benchmark: "clutter-bench".into(), seed: args.seed, protocol, physics: params.settings(), scenes: entries };
    std::fs::write(args.out.join("manifest.json"), serde_json::to_string_pretty(&manifest)? + "\n")?;
    let attempts: u32 = manifest.scenes.iter().map(|e| e.attempts).sum();
    println!(
        "wrote {} scenes and manifest.json to {} ({} samples drawn, {:.1} per accepted scene)",
        manifest.scenes.len(),
        args.out.display(),
        attempts,
        f64::from(attempts) / manifest.scenes.len().max(1) as f64
    );
    Ok(exit::OK)
}
