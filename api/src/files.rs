//! Turning path arguments into episode files.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

/// Expands files and directories (recursively, `*.mcap`) into a sorted list of files.
pub fn expand_mcap_paths(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let out = expand_mcap_paths_or_none(paths)?;
    if out.is_empty() {
        bail!(
            "no .mcap files found in {}",
            paths
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(out)
}

/// [`expand_mcap_paths`], where directories that exist but hold no episode
/// file (the run of a shard that got no scene) give an empty list.
pub fn expand_mcap_paths_or_none(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        let meta = std::fs::metadata(p).with_context(|| format!("{}: cannot read", p.display()))?;
        if meta.is_dir() {
            walk(p, &mut out)?;
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    // Directory symlinks are not followed, so a link loop cannot recurse forever.
    let mut entries: Vec<(PathBuf, bool)> = std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot list directory", dir.display()))?
        .filter_map(|e| {
            e.ok()
                .map(|e| (e.path(), e.file_type().is_ok_and(|t| t.is_dir())))
        })
        .collect();
    entries.sort();
    for (e, is_dir) in entries {
        if is_dir {
            walk(&e, out)?;
        } else if e.extension().is_some_and(|x| x == "mcap") {
            out.push(e);
        }
    }
    Ok(())
}

/// `1.23 MB`.
pub fn human_bytes(n: u64) -> String {
    let n = n as f64;
    if n >= 1e9 {
        format!("{:.2} GB", n / 1e9)
    } else if n >= 1e6 {
        format!("{:.2} MB", n / 1e6)
    } else if n >= 1e3 {
        format!("{:.1} kB", n / 1e3)
    } else {
        format!("{n} B")
    }
}

/// The scene files of a directory (`*.json` except `manifest.json`), or the file itself, sorted.
pub fn expand_json_paths(path: &Path) -> Result<Vec<PathBuf>> {
    let meta =
        std::fs::metadata(path).with_context(|| format!("{}: cannot read", path.display()))?;
    if !meta.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut out: Vec<PathBuf> = std::fs::read_dir(path)
        .with_context(|| format!("{}: cannot list directory", path.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|x| x == "json")
                && p.file_name().is_some_and(|n| n != "manifest.json")
        })
        .collect();
    out.sort();
    Ok(out)
}
