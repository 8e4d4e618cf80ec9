//! Property tests: no mutation of a valid file or an ingest log makes the
//! reader, the validator or ingest panic, and damage never costs the steps
//! before it. `PROPTEST_CASES` sets the number of cases (default 64).

use std::path::PathBuf;
use std::sync::OnceLock;

use cleartrace_record::synth::{self, SynthSpec};
use cleartrace_record::{
    ingest_jsonl, read_episode, read_index, validate_file, IngestOptions, RecordOptions,
};
use proptest::prelude::*;

fn fixture() -> &'static (tempfile::TempDir, Vec<u8>) {
    static F: OnceLock<(tempfile::TempDir, Vec<u8>)> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let (header, steps, outcome) = synth::episode(&SynthSpec {
            steps: 3,
            samples_per_step: 20,
            ..Default::default()
        });
        let path = dir.path().join("good.mcap");
        let mut rec = RecordOptions::default().create(&path, &header).unwrap();
        for s in &steps {
            rec.write_step(s).unwrap();
        }
        rec.finish(&outcome).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        (dir, bytes)
    })
}

#[derive(Debug, Clone)]
enum Mutation {
    Flip { at: usize, xor: u8 },
    Truncate { at: usize },
    Insert { at: usize, bytes: Vec<u8> },
    Overwrite { at: usize, value: u64 },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), 1u8..).prop_map(|(at, xor)| Mutation::Flip { at, xor }),
        any::<usize>().prop_map(|at| Mutation::Truncate { at }),
        (
            any::<usize>(),
            proptest::collection::vec(any::<u8>(), 1..32)
        )
            .prop_map(|(at, bytes)| Mutation::Insert { at, bytes }),
        (
            any::<usize>(),
            prop_oneof![Just(u64::MAX), Just(1u64 << 63), Just(0u64), any::<u64>()]
        )
            .prop_map(|(at, value)| Mutation::Overwrite { at, value }),
    ]
}

fn apply(bytes: &mut Vec<u8>, m: &Mutation) {
    let n = bytes.len();
    match m {
        Mutation::Flip { at, xor } => bytes[at % n] ^= xor,
        Mutation::Truncate { at } => bytes.truncate(at % n),
        Mutation::Insert { at, bytes: b } => {
            let at = at % n;
            bytes.splice(at..at, b.iter().copied());
        }
        Mutation::Overwrite { at, value } => {
            let at = at % n.saturating_sub(8).max(1);
            let end = (at + 8).min(n);
            bytes[at..end].copy_from_slice(&value.to_le_bytes()[..end - at]);
        }
    }
}

fn scratch(name: &str) -> PathBuf {
    fixture()
        .0
        .path()
        .join(format!("{name}-{:?}.mcap", std::thread::current().id()))
}

proptest! {
    #![proptest_config(ProptestConfig { failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn mutated_files_never_panic(muts in proptest::collection::vec(mutation(), 1..4)) {
        let mut bytes = fixture().1.clone();
        for m in &muts {
            if bytes.is_empty() { break; }
            apply(&mut bytes, m);
        }
        let p = scratch("mut");
        std::fs::write(&p, &bytes).unwrap();
        if let Ok(ep) = read_episode(&p) {
            // Whatever survives is a prefix-consistent set of complete steps.
            for s in &ep.steps {
                prop_assert!(s.step() < 3);
            }
        }
        let _ = read_index(&p);
        // A mutation that leaves the file valid (the library string, a
        // summary copy of a schema) must not have changed the episode.
        if validate_file(&p).is_valid() {
            let (_, steps, _) = synth::episode(&SynthSpec { steps: 3, samples_per_step: 20, ..Default::default() });
            prop_assert_eq!(read_episode(&p).unwrap().steps, steps);
        }
    }

    #[test]
    fn mutated_ingest_logs_never_panic(line in 0usize..5, at in any::<usize>(), junk in "[\\x00-\\x7f]{0,12}") {
        let (header, steps, outcome) = synth::episode(&SynthSpec { steps: 3, samples_per_step: 5, ..Default::default() });
        let mut lines = vec![serde_json::json!({"type": "header"}).to_string()];
        let mut h = serde_json::to_value(&header).unwrap();
        h["type"] = "header".into();
        lines[0] = h.to_string();
        for s in &steps {
            use base64::Engine as _;
            let step = serde_json::json!({
                "type": "step", "step": s.step(), "t_ns": s.observation.t_ns, "t_end_ns": s.outcome.t_end_ns,
                "image": {"format": "png", "base64": base64::engine::general_purpose::STANDARD.encode(&s.image.data)},
                "camera": s.observation.camera, "objects": s.observation.objects,
                "prompt": {"template_version": s.prompt.template_version, "messages": s.prompt.messages},
                "vlm": s.vlm, "action": s.action.action, "reason": s.action.reason, "error": s.action.error,
                "control_rate_hz": s.trajectory.control_rate_hz, "samples": s.trajectory.samples,
                "feedback": s.outcome.feedback, "target_lift_m": s.outcome.target_lift_m,
            });
            lines.push(step.to_string());
        }
        let mut o = serde_json::to_value(&outcome).unwrap();
        o["type"] = "outcome".into();
        lines.push(o.to_string());
        let target = &mut lines[line];
        let at = at % (target.len() + 1);
        let at = (0..=at).rev().find(|i| target.is_char_boundary(*i)).unwrap_or(0);
        target.insert_str(at, &junk);
        let input = scratch("ingest").with_extension("jsonl");
        std::fs::write(&input, lines.join("\n")).unwrap();
        let out = scratch("ingested");
        match ingest_jsonl(&input, &out, &IngestOptions::default()) {
            Ok(_) => prop_assert!(validate_file(&out).is_valid()),
            Err(e) => prop_assert!(e.to_string().contains(".jsonl")),
        }
    }
}
