use cleartrace_record::synth::{self, SynthSpec};
use cleartrace_record::{
    read_episode, read_index, recover, validate_file, RecordError, RecordOptions,
};
use cleartrace_schemas::EpisodeOutcome;

fn write(dir: &std::path::Path, name: &str, spec: &SynthSpec) -> std::path::PathBuf {
    let (header, steps, outcome) = synth::episode(spec);
    let path = dir.join(name);
    record(&path, &header, &steps, &outcome);
    path
}

fn record(
    path: &std::path::Path,
    header: &cleartrace_schemas::EpisodeHeader,
    steps: &[cleartrace_schemas::StepRecord],
    outcome: &EpisodeOutcome,
) {
    let mut rec = RecordOptions::default().create(path, header).unwrap();
    for s in steps {
        rec.write_step(s).unwrap();
    }
    rec.finish(outcome).unwrap();
}

#[test]
fn an_episode_reads_back_exactly_as_written() {
    let dir = tempfile::tempdir().unwrap();
    let spec = SynthSpec {
        steps: 5,
        invalid_reply_at: Some(2),
        ..Default::default()
    };
    let (header, steps, outcome) = synth::episode(&spec);
    let path = write(dir.path(), "a.mcap", &spec);
    let ep = read_episode(&path).unwrap();
    assert_eq!(ep.header, header);
    assert_eq!(ep.steps, steps);
    assert_eq!(ep.outcome, Some(outcome));
    assert!(!ep.is_damaged(), "{:?}", ep.report.damage);
    assert!(ep.report.problems.is_empty(), "{:?}", ep.report.problems);
    let v = validate_file(&path);
    assert!(v.is_valid(), "{:?}", v.problems);
    let idx = read_index(&path).unwrap();
    assert!(idx.from_summary);
    assert_eq!(idx.index, ep.index());
}

#[test]
fn same_input_gives_byte_identical_files() {
    let dir = tempfile::tempdir().unwrap();
    let spec = SynthSpec::default();
    let a = std::fs::read(write(dir.path(), "a.mcap", &spec)).unwrap();
    let b = std::fs::read(write(dir.path(), "b.mcap", &spec)).unwrap();
    assert_eq!(a, b);
}

#[test]
fn steps_must_come_in_order_and_be_consistent() {
    let dir = tempfile::tempdir().unwrap();
    let (header, steps, _) = synth::episode(&SynthSpec::default());
    let path = dir.path().join("gap.mcap");
    let mut rec = RecordOptions::default().create(&path, &header).unwrap();
    rec.write_step(&steps[0]).unwrap();
    let err = rec.write_step(&steps[2]).unwrap_err().to_string();
    assert!(err.contains("expected step 1 next"), "{err}");
    let mut bad = steps[1].clone();
    bad.prompt.sha256 = "0".repeat(64);
    bad.trajectory.step = 7;
    let err = rec.write_step(&bad).unwrap_err().to_string();
    assert!(
        err.contains("prompt.sha256 does not match")
            && err.contains("trajectory is numbered step 7"),
        "{err}"
    );
    let mut nan = steps[1].clone();
    nan.trajectory.samples[3].q_rad[4] = f64::NAN;
    let err = rec.write_step(&nan).unwrap_err().to_string();
    assert!(err.contains("samples[3].q_rad[4] is not finite"), "{err}");
    rec.abandon().unwrap();
}

#[test]
fn finishing_with_missing_steps_is_an_error_that_keeps_the_steps() {
    let dir = tempfile::tempdir().unwrap();
    let (header, steps, outcome) = synth::episode(&SynthSpec {
        steps: 4,
        ..Default::default()
    });
    let path = dir.path().join("short.mcap");
    let mut rec = RecordOptions::default().create(&path, &header).unwrap();
    rec.write_step(&steps[0]).unwrap();
    rec.write_step(&steps[1]).unwrap();
    let err = rec.finish(&outcome).unwrap_err();
    assert!(matches!(err, RecordError::Integrity { .. }));
    assert!(err.to_string().contains("steps 2..3 are missing"), "{err}");
    let ep = read_episode(&path).unwrap();
    assert_eq!(ep.steps.len(), 2);
    assert!(ep.outcome.is_none());
    let v = validate_file(&path);
    assert!(
        v.problems.iter().any(|p| p.contains("no episode outcome")),
        "{:?}",
        v.problems
    );
}

#[test]
fn a_dropped_recorder_still_leaves_a_readable_file() {
    let dir = tempfile::tempdir().unwrap();
    let (header, steps, _) = synth::episode(&SynthSpec::default());
    let path = dir.path().join("dropped.mcap");
    {
        let mut rec = RecordOptions::default().create(&path, &header).unwrap();
        rec.write_step(&steps[0]).unwrap();
    }
    let ep = read_episode(&path).unwrap();
    assert_eq!(ep.steps.len(), 1);
    assert!(!ep.is_damaged());
}

#[test]
fn a_file_being_recorded_reads_as_every_step_written_so_far() {
    // Steps of about 70 kB: the file soon outgrows what one read of it asks
    // for at once, and each step's chunk is written whole when the step is.
    let dir = tempfile::tempdir().unwrap();
    let (header, steps, outcome) = synth::episode(&SynthSpec::perf_io(8));
    let path = dir.path().join("live.mcap");
    let mut rec = RecordOptions::default().create(&path, &header).unwrap();
    for (k, s) in steps.iter().enumerate() {
        rec.write_step(s).unwrap();
        let ep = read_episode(&path).unwrap();
        assert_eq!(ep.steps, steps[..=k], "after step {k}");
        assert_eq!(ep.outcome, None);
        let damage = ep.report.damage.unwrap_or_default();
        assert!(damage.contains("(truncated)"), "after step {k}: {damage}");
    }
    assert!(std::fs::metadata(&path).unwrap().len() > 512 << 10);
    rec.finish(&outcome).unwrap();
    let ep = read_episode(&path).unwrap();
    assert!(!ep.is_damaged(), "{:?}", ep.report.damage);
    assert_eq!((ep.steps, ep.outcome), (steps, Some(outcome)));
}

#[test]
fn every_truncation_keeps_the_steps_before_it_and_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let spec = SynthSpec {
        steps: 4,
        samples_per_step: 30,
        ..Default::default()
    };
    let (_, steps, outcome) = synth::episode(&spec);
    let path = write(dir.path(), "full.mcap", &spec);
    let bytes = std::fs::read(&path).unwrap();
    let mut seen_counts = std::collections::BTreeSet::new();
    let cut_points: Vec<usize> = (8..bytes.len()).step_by(61).collect();
    for cut in cut_points {
        let t = dir.path().join("cut.mcap");
        std::fs::write(&t, &bytes[..cut]).unwrap();
        let Ok(ep) = read_episode(&t) else { continue };
        assert!(ep.is_damaged(), "cut at {cut} not detected");
        let n = ep.steps.len();
        assert_eq!(ep.steps[..], steps[..n], "cut at {cut}");
        // Recovering every cut is slow in debug builds: recover the first cut
        // that reaches each step count, and every 16th besides.
        if !seen_counts.insert(n) && cut % 16 != 0 {
            continue;
        }
        let out = dir.path().join("rec.mcap");
        let r = recover(&t, &out).unwrap();
        assert!(!r.lossless);
        assert_eq!(r.steps_recovered as usize, n);
        let v = validate_file(&out);
        assert!(v.is_valid(), "cut at {cut}: {:?}", v.problems);
        let back = read_episode(&out).unwrap();
        assert_eq!(back.steps[..], steps[..n]);
        let o: &EpisodeOutcome = back.outcome.as_ref().unwrap();
        assert_eq!(o.steps as usize, n);
    }
    assert!(
        seen_counts.len() >= 4,
        "cuts covered only {seen_counts:?} step counts"
    );
    // A whole file recovers losslessly with its own outcome.
    let out = dir.path().join("whole.mcap");
    let r = recover(&path, &out).unwrap();
    assert!(r.lossless, "{:?}", r.losses);
    assert_eq!(read_episode(&out).unwrap().outcome, Some(outcome));
}

/// Format 1.2 writes the trajectory as protobuf; a header of an older minor
/// (a recovered or ingested 1.1 episode) is written as that minor, with the
/// JSON trajectory and its version in the index metadata, and both read
/// back to the same episode.
#[test]
fn the_trajectory_is_protobuf_in_1_2_and_json_in_an_older_minor() {
    let dir = tempfile::tempdir().unwrap();
    let (header, steps, outcome) = synth::episode(&SynthSpec {
        steps: 3,
        ..Default::default()
    });
    let mut old = header.clone();
    old.format_version = "1.1".parse().unwrap();
    for (name, h, encoding) in [
        ("new.mcap", &header, "protobuf"),
        ("old.mcap", &old, "json"),
    ] {
        let path = dir.path().join(name);
        record(&path, h, &steps, &outcome);
        let ep = read_episode(&path).unwrap();
        assert_eq!(ep.steps, steps, "{name}");
        let (_, schema_encoding, message_encoding) =
            &ep.report.channels[cleartrace_schemas::topics::TRAJECTORY];
        assert_eq!(message_encoding, encoding, "{name}");
        let schema_want = if encoding == "json" {
            "jsonschema"
        } else {
            "protobuf"
        };
        assert_eq!(schema_encoding, schema_want, "{name}");
        let version = &ep
            .report
            .metadata
            .iter()
            .find(|(n, _)| n == "cleartrace.index")
            .unwrap()
            .1["format_version"];
        assert_eq!(*version, h.format_version.to_string(), "{name}");
        assert!(validate_file(&path).is_valid(), "{name}");
    }
}
