//! A recorder killed with SIGKILL at random points loses at most the step in
//! progress: `recover` salvages every step that had been reported flushed,
//! with identical content.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use cleartrace_record::synth::{self, SynthSpec};
use cleartrace_record::{read_episode, recover, validate_file};

/// SplitMix64, so that the kill points are reproducible.
fn next(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[test]
#[cfg(unix)]
fn sigkill_at_random_points_loses_at_most_the_step_in_progress() {
    let dir = tempfile::tempdir().unwrap();
    let steps = 24;
    let mut rng = 0x5eed_u64;
    let mut kills = 0;
    for trial in 0..22u64 {
        let seed = 100 + trial;
        let out = dir.path().join(format!("kill-{trial}.mcap"));
        let mut child = Command::new(env!("CARGO_BIN_EXE_cleartrace"))
            .args([
                "fixtures",
                "synth-record",
                "--steps",
                &steps.to_string(),
                "--seed",
                &seed.to_string(),
                "--pause-ms",
                "2",
                "--out",
            ])
            .arg(&out)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        // Kill after a random number of flushed steps, plus a random delay
        // so that the kill also lands in the middle of writing a step.
        let kill_after = (next(&mut rng) % (steps as u64 - 2)) as u32;
        let delay_us = next(&mut rng) % 3000;
        let mut flushed: Option<u32> = None;
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        for line in lines.by_ref() {
            let line = line.unwrap();
            if let Some(n) = line.strip_prefix("flushed ") {
                flushed = Some(n.parse().unwrap());
                if flushed == Some(kill_after) {
                    break;
                }
            }
        }
        std::thread::sleep(Duration::from_micros(delay_us));
        child.kill().unwrap(); // SIGKILL on unix
        child.wait().unwrap();
        // Steps reported after the kill decision may also have landed; count them.
        for line in lines.map_while(Result::ok) {
            if let Some(n) = line.strip_prefix("flushed ") {
                flushed = Some(n.parse().unwrap());
            }
        }
        kills += 1;
        let reported = flushed.map(|n| n + 1).unwrap_or(0) as usize;

        let (_, expected, _) = synth::episode(&SynthSpec::streaming(steps, seed));
        let recovered = dir.path().join(format!("kill-{trial}.recovered.mcap"));
        let report = recover(&out, &recovered)
            .unwrap_or_else(|e| panic!("trial {trial}: recover failed: {e}"));
        let n = report.steps_recovered as usize;
        assert!(
            n >= reported,
            "trial {trial}: {reported} steps were flushed but only {n} recovered"
        );
        assert!(
            n <= reported + 1,
            "trial {trial}: recovered {n} steps, more than were written ({reported}+1)"
        );
        let back = read_episode(&recovered).unwrap();
        assert_eq!(
            back.steps[..],
            expected[..n],
            "trial {trial}: recovered steps differ from what was recorded"
        );
        let v = validate_file(&recovered);
        assert!(v.is_valid(), "trial {trial}: {:?}", v.problems);
    }
    assert!(kills >= 20);
}
