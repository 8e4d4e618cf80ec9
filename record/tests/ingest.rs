use std::path::{Path, PathBuf};

use cleartrace_record::{ingest_jsonl, read_episode, validate_file, IngestOptions};

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/format/ingest")
}

fn opts(images: &Path) -> IngestOptions {
    IngestOptions {
        images_dir: Some(images.to_path_buf()),
        max_line_bytes: None,
    }
}

#[test]
fn the_fixture_log_ingests_into_a_valid_recording() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ingested.mcap");
    let s = ingest_jsonl(
        fixture_dir().join("episode.jsonl"),
        &out,
        &opts(&fixture_dir().join("images")),
    )
    .unwrap();
    assert_eq!(s.steps, 4);
    let v = validate_file(&out);
    assert!(v.is_valid(), "{:?}", v.problems);
    let ep = read_episode(&out).unwrap();
    assert_eq!(ep.header.source, cleartrace_schemas::Source::Real);
    assert_eq!(
        ep.steps[2].image.data,
        std::fs::read(fixture_dir().join("images/step-002.png")).unwrap()
    );
}

/// Runs ingest on the fixture log with `edit` applied to its lines and
/// returns the error text.
fn ingest_error(edit: impl Fn(&mut Vec<String>)) -> String {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(fixture_dir().join("episode.jsonl")).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    edit(&mut lines);
    let input = dir.path().join("edited.jsonl");
    std::fs::write(&input, lines.join("\n")).unwrap();
    let out = dir.path().join("out.mcap");
    let e = ingest_jsonl(&input, &out, &opts(&fixture_dir().join("images")))
        .unwrap_err()
        .to_string();
    assert!(
        !out.exists(),
        "a failed ingest must not leave an output file"
    );
    assert!(!out.with_extension("mcap.partial").exists());
    assert!(e.contains("edited.jsonl"), "{e}");
    e
}

fn set_image_path(lines: &mut [String], line: usize, path: &str) {
    let mut v: serde_json::Value = serde_json::from_str(&lines[line]).unwrap();
    v["image"]["path"] = path.into();
    lines[line] = v.to_string();
}

#[test]
fn malformed_lines_are_named_by_line_number() {
    let e = ingest_error(|l| {
        let half = l[2].len() / 2;
        l[2].truncate(half)
    });
    assert!(e.contains("line 3: not a valid ingest line"), "{e}");
    let e = ingest_error(|l| l.insert(1, "{\"type\": \"spaceship\"}".into()));
    assert!(
        e.contains("line 2: not a valid ingest line: unknown variant `spaceship`"),
        "{e}"
    );
    let e = ingest_error(|l| {
        l.pop();
    });
    assert!(e.contains("no outcome line"), "{e}");
    let e = ingest_error(|l| {
        l.remove(2);
    });
    assert!(e.contains("line 3: step 2: expected step 1 next"), "{e}");
    let e = ingest_error(|l| l.push(l[1].clone()));
    assert!(e.contains("line 7: content after the outcome line"), "{e}");
    let e = ingest_error(|l| {
        let h = l.remove(0);
        l.insert(1, h);
    });
    assert!(
        e.contains("line 1: a step line before the header line"),
        "{e}"
    );
}

/// An outcome that contradicts the steps (a lift, a time, a success
/// nobody could tell) is refused with its line, not written as a file
/// that `validate` then rejects.
#[test]
fn an_outcome_that_contradicts_the_steps_is_refused_by_line() {
    let last = |l: &Vec<String>| l.len() - 1;
    let edit = |key: &'static str, value: serde_json::Value| {
        move |l: &mut Vec<String>| {
            let k = last(l);
            let mut v: serde_json::Value = serde_json::from_str(&l[k]).unwrap();
            v[key] = value.clone();
            l[k] = v.to_string();
        }
    };
    for (key, value, says) in [
        (
            "final_target_lift_m",
            serde_json::json!(0.0195),
            "final_target_lift_m is 0.0195",
        ),
        (
            "max_target_lift_m",
            serde_json::json!(0.0195),
            "max_target_lift_m is 0.0195",
        ),
        (
            "episode_time_s",
            serde_json::json!(20.7),
            "episode_time_s is 20.7",
        ),
        ("success", serde_json::Value::Null, "success is null"),
    ] {
        let e = ingest_error(edit(key, value));
        assert!(e.contains("line 6: "), "{key}: {e}");
        assert!(e.contains(says), "{key}: {e}");
    }
}

#[test]
fn image_paths_may_not_leave_the_images_directory() {
    let e = ingest_error(|l| set_image_path(l, 1, "../episode.jsonl"));
    assert!(
        e.contains("line 2") && e.contains("may not contain `..`"),
        "{e}"
    );
    let e = ingest_error(|l| set_image_path(l, 1, "/etc/passwd"));
    assert!(e.contains("must be relative to --images"), "{e}");
    let e = ingest_error(|l| set_image_path(l, 1, "missing.png"));
    assert!(e.contains("line 2: image \"missing.png\""), "{e}");
    let e = ingest_error(|l| set_image_path(l, 1, "../../Cargo.toml"));
    assert!(e.contains("may not contain `..`"), "{e}");
}

#[cfg(unix)]
#[test]
fn a_symlink_out_of_the_images_directory_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let images = dir.path().join("images");
    std::fs::create_dir(&images).unwrap();
    for e in std::fs::read_dir(fixture_dir().join("images")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), images.join(e.file_name())).unwrap();
    }
    std::os::unix::fs::symlink(fixture_dir().join("episode.jsonl"), images.join("link.png"))
        .unwrap();
    let text = std::fs::read_to_string(fixture_dir().join("episode.jsonl")).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    set_image_path(&mut lines, 1, "link.png");
    let input = dir.path().join("link.jsonl");
    std::fs::write(&input, lines.join("\n")).unwrap();
    let e = ingest_jsonl(&input, dir.path().join("o.mcap"), &opts(&images))
        .unwrap_err()
        .to_string();
    assert!(e.contains("leads outside --images"), "{e}");
}

#[test]
fn an_overlong_line_is_refused_without_reading_it_all() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("long.jsonl");
    std::fs::write(&input, vec![b'x'; 4096]).unwrap();
    let o = IngestOptions {
        images_dir: None,
        max_line_bytes: Some(1024),
    };
    let e = ingest_jsonl(&input, dir.path().join("o.mcap"), &o)
        .unwrap_err()
        .to_string();
    assert!(e.contains("line 1: line is longer than 1024 bytes"), "{e}");
}

/// `--images` that is a file, missing, or empty: the message names
/// `--images`, not only the log and the image.
#[test]
fn a_wrong_images_directory_is_named_as_such() {
    let dir = tempfile::tempdir().unwrap();
    let log = fixture_dir().join("episode.jsonl");
    let run = |images: &Path| {
        ingest_jsonl(&log, dir.path().join("o.mcap"), &opts(images))
            .unwrap_err()
            .to_string()
    };
    let e = run(&log);
    assert!(e.contains("--images names a file"), "{e}");
    let e = run(&dir.path().join("no-such-dir"));
    assert!(e.contains("--images") && e.contains("no-such-dir"), "{e}");
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let e = run(&empty);
    assert!(
        e.contains("\"step-000.png\" is not in --images") && e.contains("empty"),
        "{e}"
    );
    assert!(!dir.path().join("o.mcap").exists());
}

/// A robot without a camera: steps without `image`, `camera` and
/// `objects` ingest, with those parts listed as absent.
#[test]
fn a_step_without_image_camera_or_objects_is_recorded_as_absent() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(fixture_dir().join("episode.jsonl")).unwrap();
    let lines: Vec<String> = text
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            if v["type"] == "step" {
                let o = v.as_object_mut().unwrap();
                o.remove("image");
                o.remove("camera");
                o.remove("objects");
                // The prompt no longer refers to an image of the step.
                for m in o["prompt"]["messages"].as_array_mut().unwrap() {
                    if let Some(parts) = m["content"].as_array_mut() {
                        parts.retain(|p| p["type"] != "image_url");
                    }
                }
            }
            v.to_string()
        })
        .collect();
    let input = dir.path().join("blind.jsonl");
    std::fs::write(&input, lines.join("\n")).unwrap();
    let out = dir.path().join("blind.mcap");
    ingest_jsonl(&input, &out, &IngestOptions::default()).unwrap();
    let v = validate_file(&out);
    assert!(v.is_valid(), "{:?}", v.problems);
    let ep = read_episode(&out).unwrap();
    use cleartrace_schemas::AbsentPart::*;
    for s in &ep.steps {
        assert_eq!(s.observation.absent, [ObjectPoses, Camera, Image]);
        assert!(s.image.data.is_empty() && s.observation.objects.is_empty());
    }
}
