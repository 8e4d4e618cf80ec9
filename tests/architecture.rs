//! ARCHITECTURE.md's crate table against the workspace as Cargo sees it:
//! every member listed once, in its folder, with exactly the workspace
//! crates its `Cargo.toml` depends on, and each above the crates that use it
//! (dependencies point up the table only).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// (crate, folder, workspace dependencies) per row, in table order.
fn table() -> Vec<(String, String, BTreeSet<String>)> {
    let text = std::fs::read_to_string(root().join("ARCHITECTURE.md")).unwrap();
    let start = text
        .find("| crate | folder |")
        .expect("ARCHITECTURE.md has the crate table");
    let code = |c: &str| c.trim().trim_matches('`').to_string();
    text[start..]
        .lines()
        .skip(2)
        .take_while(|l| l.starts_with('|'))
        .map(|l| {
            let cells: Vec<&str> = l.trim().trim_matches('|').split(" | ").collect();
            assert_eq!(cells.len(), 4, "a row of four cells: {l}");
            let deps = match cells[3].trim() {
                "-" => BTreeSet::new(),
                d => d.split(',').map(code).collect(),
            };
            (
                code(cells[0]),
                code(cells[1]).trim_end_matches('/').to_string(),
                deps,
            )
        })
        .collect()
}

/// (folder, workspace dependencies) per member, from `cargo metadata`.
fn workspace() -> BTreeMap<String, (String, BTreeSet<String>)> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let o = Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let packages = m["packages"].as_array().unwrap();
    let members: BTreeSet<String> = packages
        .iter()
        .map(|p| p["name"].as_str().unwrap().to_string())
        .collect();
    packages
        .iter()
        .map(|p| {
            let manifest = Path::new(p["manifest_path"].as_str().unwrap());
            let dir = manifest.parent().unwrap();
            let folder = dir
                .strip_prefix(root())
                .unwrap()
                .to_string_lossy()
                .into_owned();
            let deps = p["dependencies"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|d| d["kind"].is_null())
                .map(|d| d["name"].as_str().unwrap().to_string())
                .filter(|n| members.contains(n))
                .collect();
            let folder = if folder.is_empty() {
                "src".into()
            } else {
                folder
            };
            (p["name"].as_str().unwrap().to_string(), (folder, deps))
        })
        .collect()
}

#[test]
fn the_architecture_table_is_the_workspace() {
    let rows = table();
    let ws = workspace();
    let listed: Vec<&String> = rows.iter().map(|r| &r.0).collect();
    let unique: BTreeSet<&String> = listed.iter().copied().collect();
    assert_eq!(
        listed.len(),
        unique.len(),
        "a crate listed twice: {listed:?}"
    );
    let members: BTreeSet<&String> = ws.keys().collect();
    assert_eq!(
        unique, members,
        "ARCHITECTURE.md lists the workspace members"
    );
    let mut above = BTreeSet::new();
    for (name, folder, deps) in &rows {
        let (real_folder, real_deps) = &ws[name];
        assert_eq!(folder, real_folder, "{name}: its folder");
        assert_eq!(
            deps, real_deps,
            "{name}: the workspace crates its Cargo.toml depends on"
        );
        for d in deps {
            assert!(
                above.contains(d),
                "{name} depends on {d}, which the table lists below it: dependencies point up"
            );
        }
        above.insert(name.clone());
    }
}

/// Every package of a build and its features, as `cargo tree` resolves them
/// for `package` alone (as `cargo build -p PACKAGE` and maturin do).
fn features_of(package: &str) -> BTreeMap<String, String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let o = Command::new(cargo)
        .args([
            "tree",
            "--offline",
            "--locked",
            "-p",
            package,
            "-e",
            "normal,build",
            "--prefix",
            "none",
            "-f",
            "{p}|{f}",
        ])
        .current_dir(root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout)
        .unwrap()
        .lines()
        .filter_map(|l| {
            let (p, f) = l.split_once('|')?;
            Some((p.trim().to_string(), f.trim_end_matches(" (*)").to_string()))
        })
        .collect()
}

/// The Python package (`pip install ./python`) reuses the release build of
/// the command line in the same build directory only if every crate they
/// share is built with the same features: one feature more on a crate low
/// in the tree rebuilds everything above it.
#[test]
fn the_python_package_builds_its_dependencies_with_the_command_lines_features() {
    let cli = features_of("cleartrace");
    let python = features_of("cleartrace-python");
    let differ: Vec<String> = cli
        .iter()
        .filter_map(|(p, f)| match python.get(p) {
            Some(g) if g != f => Some(format!("{p}: [{f}] for the CLI, [{g}] for Python")),
            None => Some(format!("{p}: not in the Python build")),
            _ => None,
        })
        .collect();
    assert!(differ.is_empty(), "{differ:#?}");
    let own: Vec<&String> = python.keys().filter(|p| !cli.contains_key(*p)).collect();
    assert!(
        own.iter().all(|p| p.starts_with("cleartrace-python")
            || p.starts_with("pyo3")
            || p.starts_with("target-lexicon")),
        "the Python build adds more than PyO3: {own:?}"
    );
}

/// Each subcommand is flags to library calls: what several of them share
/// lives in the libraries or beside the subcommands (`src/args.rs`,
/// `src/show.rs`), never in another subcommand.
#[test]
fn subcommands_do_not_import_each_other() {
    let mut found = Vec::new();
    let dir = root().join("src/cmd");
    let mut files: Vec<PathBuf> = Vec::new();
    let mut stack = vec![dir.clone()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                files.push(p);
            }
        }
    }
    assert!(files.len() > 5, "the subcommands are in src/cmd");
    for f in &files {
        let rel = f.strip_prefix(&dir).unwrap();
        // `record/ingest.rs` is `record`'s own: its first path component.
        let own = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy()
            .trim_end_matches(".rs")
            .to_string();
        let text = std::fs::read_to_string(f).unwrap();
        for (i, line) in text.lines().enumerate() {
            let mut rest = line;
            while let Some(at) = rest.find("crate::cmd::") {
                let name: String = rest[at + "crate::cmd::".len()..]
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect();
                if name != own {
                    found.push(format!("{}:{}: crate::cmd::{name}", rel.display(), i + 1));
                }
                rest = &rest[at + 1..];
            }
        }
    }
    assert!(found.is_empty(), "subcommands importing others: {found:#?}");
}
