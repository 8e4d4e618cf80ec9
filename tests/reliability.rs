//! What a careless or unlucky user does: two processes on one directory,
//! hostile ids, a full disk, a closed pipe, huge or hand-edited inputs, an
//! export stopped between its steps. Each test runs the real binary.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cleartrace"));
    c.current_dir(root());
    c
}

fn cleartrace(args: &[&str]) -> Output {
    bin().args(args).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Files and directories below `dir`, relative, sorted.
fn tree(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    fn walk(base: &Path, d: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(d).unwrap().flatten() {
            let p = e.path();
            out.push(p.strip_prefix(base).unwrap().display().to_string());
            if p.is_dir() {
                walk(base, &p, out);
            }
        }
    }
    walk(dir, dir, &mut out);
    out.sort();
    out
}

fn scene_json() -> serde_json::Value {
    let text =
        std::fs::read_to_string(root().join("fixtures/clutter-bench/apple-l1-00.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn write_scene(dir: &Path, name: &str, scene: &serde_json::Value) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, serde_json::to_string_pretty(scene).unwrap()).unwrap();
    p
}

#[test]
fn a_second_record_on_the_same_run_directory_is_refused_naming_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let args = ["record", "--method", "full", "--jobs", "1", "--out"];
    // Far more episodes than the checks below take: the first run holds the
    // lock throughout, and is stopped with Ctrl-C once they are done.
    let first = bin()
        .args(args)
        .arg(&run)
        .args(["--limit", "200"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = first.id().to_string();
    // The lock file holds the owner's pid once the lock is taken.
    let lock = run.join(".cleartrace.lock");
    let t = std::time::Instant::now();
    while std::fs::read_to_string(&lock)
        .ok()
        .map(|s| s.trim().to_string())
        != Some(pid.clone())
    {
        assert!(t.elapsed().as_secs() < 60, "the first record never locked");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    for extra in [&[][..], &["--resume"][..]] {
        let second = bin()
            .args(args)
            .arg(&run)
            .args(["--limit", "2"])
            .args(extra)
            .output()
            .unwrap();
        assert_eq!(second.status.code(), Some(2), "{}", stderr(&second));
        let e = stderr(&second);
        assert!(e.contains(&format!("pid {pid}")), "{e}");
        assert!(e.contains("in use by another cleartrace process"), "{e}");
    }
    // SAFETY: signals the child started above, which has not been waited for.
    unsafe {
        libc::kill(first.id() as libc::pid_t, libc::SIGINT);
    }
    let out = first.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(1), "interrupted: {}", stderr(&out));
    let v = cleartrace(&["validate", s(&run)]);
    assert_eq!(v.status.code(), Some(0), "{}", stdout(&v));
    // Released when the owner ends: the next run proceeds.
    let again = bin()
        .args(args)
        .arg(&run)
        .args(["--limit", "1", "--resume"])
        .output()
        .unwrap();
    assert_eq!(again.status.code(), Some(0), "{}", stderr(&again));
}

#[test]
fn an_export_and_an_mcp_server_refuse_a_locked_directory() {
    use cleartrace_record::durable::DirLock;
    let dir = tempfile::tempdir().unwrap();
    let me = format!("pid {}", std::process::id());
    let dataset = dir.path().join("dataset");
    let _held = DirLock::acquire_file(&dir.path().join(".dataset.lock"), &dataset).unwrap();
    let o = cleartrace(&["analyze", "export", "fixtures/format", "-o", s(&dataset)]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains(&me), "{}", stderr(&o));
    assert!(!dataset.exists());

    let rec = dir.path().join("mcp");
    std::fs::create_dir(&rec).unwrap();
    let _held = DirLock::acquire(&rec).unwrap();
    let o = bin()
        .args(["serve", "mcp", "--record-dir", s(&rec)])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains(&me), "{}", stderr(&o));
}

#[test]
fn scene_ids_that_would_escape_the_run_directory_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let scenes = dir.path().join("scenes");
    let run = dir.path().join("runs").join("run");
    std::fs::create_dir_all(&scenes).unwrap();
    let abs = dir.path().join("absolute").display().to_string();
    let long = "x".repeat(201);
    for id in [
        "../escaped",
        "..",
        abs.as_str(),
        "a/b",
        "a\\b",
        "nul\0byte",
        long.as_str(),
        "",
    ] {
        let mut scene = scene_json();
        scene["scene_id"] = id.into();
        let f = write_scene(&scenes, "scene.json", &scene);
        let o = cleartrace(&[
            "record",
            "--scenes",
            s(&f),
            "--method",
            "no-vlm",
            "--out",
            s(&run),
        ]);
        assert_eq!(o.status.code(), Some(2), "{id:?}: {}", stderr(&o));
        let e = stderr(&o);
        assert!(
            e.contains("scene_id") && e.contains("scene.json"),
            "{id:?}: {e}"
        );
    }
    // Nothing was written anywhere: not the run, not beside it, not at the absolute path.
    assert_eq!(tree(dir.path()), ["scenes", "scenes/scene.json"]);

    // Two files with one scene id would write one episode file twice.
    let a = scene_json();
    write_scene(&scenes, "a.json", &a);
    write_scene(&scenes, "b.json", &a);
    std::fs::remove_file(scenes.join("scene.json")).unwrap();
    let o = cleartrace(&["record", "--scenes", s(&scenes), "--out", s(&run)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("must be unique"), "{}", stderr(&o));
}

/// Runs the binary with a file size limit (the shell's `ulimit -f`): writes
/// past it fail with EFBIG, as on a full disk.
#[cfg(unix)]
fn with_file_size_limit(cmd: &mut Command, bytes: u64) -> Output {
    use std::os::unix::process::CommandExt;
    unsafe {
        cmd.pre_exec(move || {
            let lim = libc::rlimit {
                rlim_cur: bytes as libc::rlim_t,
                rlim_max: bytes as libc::rlim_t,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // Otherwise the kernel ends the process with SIGXFSZ.
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            Ok(())
        });
    }
    cmd.output().unwrap()
}

#[cfg(unix)]
#[test]
fn a_full_disk_is_named_with_its_path_and_leaves_no_partial_files() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let args = [
        "record", "--method", "no-vlm", "--limit", "2", "--jobs", "1", "--out",
    ];
    // An episode file needs far more than 20 kB.
    let o = with_file_size_limit(bin().args(args).arg(&run), 20_000);
    // The machine failed, not the input: exit 4.
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains(&run.join("apple-l1-00-no-vlm.mcap").display().to_string()),
        "{e}"
    );
    assert!(e.contains("file size limit"), "{e}");
    assert!(!e.contains("attempted another write"), "{e}");
    assert!(!e.contains("panicked"), "{e}");
    let partials: Vec<_> = tree(&run)
        .into_iter()
        .filter(|f| f.ends_with(".partial"))
        .collect();
    assert!(partials.is_empty(), "{partials:?}");

    // The episodes fit; the manifest of the resumed run does not.
    let o = bin().args(args).arg(&run).output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let o = with_file_size_limit(bin().args(args).arg(&run).arg("--resume"), 300);
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("manifest.json"), "{e}");
    assert!(e.contains("file size limit"), "{e}");
    // One mention of the OS error, not two.
    assert_eq!(e.matches("os error").count(), 1, "{e}");
    assert!(!run.join("manifest.json.partial").exists());
    assert!(run.join("manifest.json").exists(), "the old manifest stays");

    // Two jobs, both writer threads failing: every error line names its
    // file once, however the failure reached it.
    let run2 = dir.path().join("run2");
    let o = with_file_size_limit(
        bin()
            .args([
                "record", "--method", "full", "--limit", "3", "--jobs", "2", "--out",
            ])
            .arg(&run2),
        8_000,
    );
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    let e = stderr(&o);
    let errors: Vec<&str> = e.lines().filter(|l| l.starts_with("error:")).collect();
    assert!(!errors.is_empty(), "{e}");
    for line in errors {
        let file = line
            .split_whitespace()
            .find(|w| w.contains(".mcap"))
            .unwrap_or_else(|| panic!("no file named: {line}"))
            .trim_end_matches(':');
        assert_eq!(line.matches(file).count(), 1, "{line}");
        assert_eq!(line.matches("os error").count(), 1, "{line}");
    }
}

#[cfg(unix)]
#[test]
fn a_closed_pipe_ends_the_output_quietly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r.mcap");
    let bin = env!("CARGO_BIN_EXE_cleartrace");
    for cmd in [
        format!("{bin} inspect fixtures/episodes fixtures/episodes fixtures/episodes | head -1"),
        format!("{bin} validate fixtures/episodes | head -1"),
        format!(
            "{bin} recover fixtures/format/truncated.mcap -o {} | true",
            out.display()
        ),
    ] {
        let o = Command::new("bash")
            .arg("-c")
            .arg(format!("{cmd} >/dev/null; echo ${{PIPESTATUS[0]}}"))
            .current_dir(root())
            .output()
            .unwrap();
        let code: i32 = stdout(&o).trim().parse().unwrap();
        // 141: ended by SIGPIPE, what `cat` or `grep` do.
        assert!([0, 1, 3, 141].contains(&code), "{cmd}: {code}");
        assert!(stderr(&o).is_empty(), "{cmd}: {}", stderr(&o));
    }
}

/// Runs the binary with at most `bytes` of address space.
#[cfg(unix)]
fn with_memory_limit(cmd: &mut Command, bytes: u64) -> Output {
    use std::os::unix::process::CommandExt;
    unsafe {
        cmd.pre_exec(move || {
            let lim = libc::rlimit {
                rlim_cur: bytes as libc::rlim_t,
                rlim_max: bytes as libc::rlim_t,
            };
            if libc::setrlimit(libc::RLIMIT_AS, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd.output().unwrap()
}

#[cfg(unix)]
#[test]
fn oversize_inputs_are_refused_before_they_are_read() {
    let dir = tempfile::tempdir().unwrap();
    let sparse = |name: &str| {
        let p = dir.path().join(name);
        std::fs::File::create(&p).unwrap().set_len(2 << 30).unwrap();
        p
    };
    let cap = 1 << 30; // far below what reading any of them would take
    let script = sparse("script.txt");
    let o = with_memory_limit(
        bin().args([
            "record",
            "--planner",
            "scripted",
            "--script",
            s(&script),
            "--limit",
            "1",
        ]),
        cap,
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("over the 16777216 byte limit"),
        "{}",
        stderr(&o)
    );

    let config = sparse("taxonomy.json");
    let out = dir.path().join("ds");
    let o = with_memory_limit(
        bin()
            .args(["analyze", "export", "fixtures/format", "-o", s(&out)])
            .args(["--taxonomy-config", s(&config)]),
        cap,
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("over the 1048576 byte limit"),
        "{}",
        stderr(&o)
    );

    let scenes = dir.path().join("scenes");
    std::fs::create_dir(&scenes).unwrap();
    std::fs::File::create(scenes.join("big.json"))
        .unwrap()
        .set_len(2 << 30)
        .unwrap();
    let o = with_memory_limit(bin().args(["record", "--scenes", s(&scenes)]), cap);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("byte limit"), "{}", stderr(&o));

    let fake = dir.path().join("fake-dataset");
    std::fs::create_dir(&fake).unwrap();
    std::fs::File::create(fake.join("dataset.json"))
        .unwrap()
        .set_len(2 << 30)
        .unwrap();
    let o = with_memory_limit(bin().args(["analyze", "report", s(&fake)]), cap);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("byte limit"), "{}", stderr(&o));
}

#[test]
fn hand_edited_scenes_are_checked_before_anything_starts() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    // (what is wrong, the edit that makes it so, what the error must say)
    type Case = (
        &'static str,
        Box<dyn Fn(&mut serde_json::Value)>,
        &'static str,
    );
    let cases: Vec<Case> = vec![
        (
            "below the table",
            Box::new(|s| s["target"]["settled"]["translation_m"][2] = (-5.0).into()),
            "off the table",
        ),
        (
            "far above",
            Box::new(|s| s["target"]["settled"]["translation_m"][2] = 1e30.into()),
            "off the table",
        ),
        (
            "not a unit quaternion",
            Box::new(|s| s["obstacles"][0]["settled"]["rotation_xyzw"][3] = 2.0.into()),
            "not a unit quaternion",
        ),
        (
            "unknown field",
            Box::new(|s| s["target"]["size_m"] = 0.1.into()),
            "unknown field \"size_m\" in target",
        ),
        (
            "unknown top-level field",
            Box::new(|s| s["lighting"] = "dim".into()),
            "unknown field \"lighting\"",
        ),
        (
            "a yaw of 1e300",
            Box::new(|s| s["obstacles"][0]["pose"]["yaw_rad"] = 1e300.into()),
            "outside [-2 pi, 2 pi]",
        ),
        (
            "a yaw in degrees",
            Box::new(|s| s["target"]["pose"]["yaw_rad"] = (-270.0).into()),
            "outside [-2 pi, 2 pi]",
        ),
        (
            "duplicate name",
            Box::new(|s| s["obstacles"][0]["name"] = s["target"]["name"].clone()),
            "two objects are named \"apple\"",
        ),
    ];
    for (what, edit, want) in cases {
        let mut scene = scene_json();
        edit(&mut scene);
        let f = write_scene(dir.path(), "edited.json", &scene);
        let o = cleartrace(&["record", "--scenes", s(&f), "--out", s(&run)]);
        assert_eq!(o.status.code(), Some(2), "{what}");
        let e = stderr(&o);
        assert!(e.contains(want) && e.contains("edited.json"), "{what}: {e}");
        // The MCP server reads scenes the same way.
        let o = bin()
            .args(["serve", "mcp", "--scene", s(&f)])
            .stdin(Stdio::null())
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{what}");
        assert!(stderr(&o).contains(want), "{what}: {}", stderr(&o));
        // And so does the scene viewer.
        let o = cleartrace(&["sim", "view", s(&f), "-o", s(&dir.path().join("v.png"))]);
        assert_eq!(o.status.code(), Some(2), "{what}");
        assert!(stderr(&o).contains(want), "{what}: {}", stderr(&o));
    }
    assert!(!run.exists());
}

#[test]
fn taxonomy_configs_scripts_and_caches_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    for (text, want) in [
        ("[1, 2]", "must be a JSON object"),
        ("{\"hold_s\": \"two\"}", "invalid type"),
        ("{\"hold_sec\": 2}", "unknown field"),
        ("{\"format_failure_run\": 0}", "at least 1"),
    ] {
        let p = dir.path().join("t.json");
        std::fs::write(&p, text).unwrap();
        let o = cleartrace(
            &["analyze", "export", "fixtures/format", "-o", s(&out)]
                .iter()
                .copied()
                .chain(["--taxonomy-config", s(&p)])
                .collect::<Vec<_>>(),
        );
        assert_eq!(o.status.code(), Some(2), "{text}");
        assert!(stderr(&o).contains(want), "{text}: {}", stderr(&o));
    }
    assert!(!out.exists());

    let empty = dir.path().join("empty.txt");
    std::fs::write(&empty, "\n  \n").unwrap();
    let o = cleartrace(&["record", "--planner", "scripted", "--script", s(&empty)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("the script is empty"), "{}", stderr(&o));

    // A directory where a file is expected, a file where a directory is.
    let o = cleartrace(&["record", "--planner", "scripted", "--script", s(dir.path())]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("is a directory, expected a script file"),
        "{}",
        stderr(&o)
    );
    let o = cleartrace(&["record", "--cache", s(&empty)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--cache is a file"), "{}", stderr(&o));
}

#[test]
fn errors_name_the_file_once() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("target-dir");
    std::fs::create_dir_all(target.join("inside")).unwrap();
    let o = cleartrace(&["recover", "fixtures/format/success.mcap", "-o", s(&target)]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains(s(&target)), "{e}");
    assert!(
        e.contains("a directory is where a file was expected"),
        "{e}"
    );
    assert_eq!(e.matches("os error").count(), 1, "{e}");
    assert_eq!(
        tree(dir.path()),
        ["target-dir", "target-dir/inside"],
        "no partial left"
    );

    // A chunk whose length was never filled in (the writer stopped mid-chunk).
    let mut bytes = std::fs::read(root().join("fixtures/format/success.mcap")).unwrap();
    let chunk = first_chunk(&bytes);
    bytes[chunk + 1..chunk + 9].copy_from_slice(&u64::MAX.to_le_bytes());
    let bad = dir.path().join("unfilled.mcap");
    std::fs::write(&bad, &bytes).unwrap();
    let o = cleartrace(&["validate", s(&bad)]);
    let text = stdout(&o) + &stderr(&o);
    assert!(text.contains("never filled in"), "{text}");
    assert!(!text.contains("18446744073709551615"), "{text}");
}

/// Offset of the first chunk record (after the header and any attachments).
fn first_chunk(b: &[u8]) -> usize {
    let mut at = 8;
    while b[at] != 0x06 {
        at += 9 + u64::from_le_bytes(b[at + 1..at + 9].try_into().unwrap()) as usize;
    }
    at
}

/// Flips a byte (chosen by `at`) of a copy of `fixture`.
fn corrupt(dir: &Path, fixture: &str, at: impl Fn(&[u8]) -> usize) -> PathBuf {
    let mut bytes = std::fs::read(root().join(fixture)).unwrap();
    let i = at(&bytes);
    bytes[i] ^= 0x5a;
    let p = dir.join(format!("corrupt-{i}.mcap"));
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn inspect_marks_a_file_damaged_when_its_cheap_reads_disagree() {
    let dir = tempfile::tempdir().unwrap();
    let summary_start = |b: &[u8]| {
        let footer = b.len() - 8 - 29;
        u64::from_le_bytes(b[footer + 9..footer + 17].try_into().unwrap()) as usize
    };
    let cases = [
        // A byte of the summary: its CRC no longer matches.
        corrupt(dir.path(), "fixtures/format/success.mcap", |b| {
            summary_start(b) + 40
        }),
        // The uncompressed size in a chunk header: the chunk index disagrees.
        corrupt(dir.path(), "fixtures/format/success.mcap", |b| {
            first_chunk(b) + 9 + 16
        }),
    ];
    for f in &cases {
        let o = cleartrace(&["inspect", s(f)]);
        assert!(stdout(&o).contains("DAMAGED"), "{}", stdout(&o));
        let v = cleartrace(&["validate", s(f)]);
        assert_eq!(v.status.code(), Some(1), "{}", stdout(&v));
    }
    let o = cleartrace(&["inspect", "fixtures/format/success.mcap"]);
    assert!(!stdout(&o).contains("DAMAGED"));
    let help = stdout(&cleartrace(&["inspect", "--help"]));
    assert!(
        help.contains("`cleartrace validate` is the full check"),
        "{help}"
    );
}

#[test]
fn an_export_stopped_at_the_swap_leaves_a_complete_dataset_at_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("dataset");
    let export = |runs: &str, kill_at: Option<&str>| {
        let mut c = bin();
        c.args(["analyze", "export", runs, "-o", s(&ds)]);
        if let Some(k) = kill_at {
            c.env("CLEARTRACE_TEST_KILL_AT", k);
        }
        c.output().unwrap()
    };
    let episodes = |ds: &Path| -> u64 {
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(ds.join("dataset.json")).unwrap()).unwrap();
        m["runs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["episodes"].as_u64().unwrap())
            .sum()
    };
    let o = export("fixtures/format", None);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let old = episodes(&ds);

    // Stopped before the swap: the old dataset, whole.
    let o = export("fixtures/episodes", Some("export-before-swap"));
    assert_eq!(o.status.code(), Some(137), "{}", stderr(&o));
    assert_eq!(episodes(&ds), old);
    let r = cleartrace(&["analyze", "report", s(&ds), "-o", s(&dir.path().join("r1"))]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));

    // Stopped after the swap, before the old one is deleted: the new dataset, whole.
    let o = export("fixtures/episodes", Some("export-after-swap"));
    assert_eq!(o.status.code(), Some(137), "{}", stderr(&o));
    let new = episodes(&ds);
    assert_ne!(new, old);
    let r = cleartrace(&["analyze", "report", s(&ds), "-o", s(&dir.path().join("r2"))]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));

    // The next export cleans up what the stopped ones left.
    let o = export("fixtures/format", None);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(episodes(&ds), old);
    let left: Vec<String> = tree(dir.path())
        .into_iter()
        .filter(|f| f.starts_with(".dataset.partial"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}
