//! Format 1.0 files stay readable: `fixtures/compat-1.0/` keeps episodes
//! recorded before format 1.1 (by the simulation and by the synthetic
//! writer). They are read, validated, inspected and exported by this build.

use std::path::PathBuf;
use std::process::Command;

use cleartrace_analyze::rows::episode_rows;
use cleartrace_analyze::taxonomy::TaxonomyConfig;
use cleartrace_schemas::FormatVersion;

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/compat-1.0")
}

fn files() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    v.sort();
    assert!(v.len() >= 4, "{v:?}");
    v
}

#[test]
fn format_1_0_files_are_read_validated_and_inspected() {
    for f in files() {
        let ep = cleartrace_record::read_episode(&f).unwrap();
        assert_eq!(
            ep.header.format_version,
            FormatVersion { major: 1, minor: 0 },
            "{}",
            f.display()
        );
        assert!(!ep.is_damaged(), "{}", f.display());
        // 1.0 files have none of the 1.1 additions.
        assert!(ep.steps.iter().all(|s| s.outcome.objects_after.is_empty()
            && s.trajectory
                .samples
                .iter()
                .all(|t| t.obstacle_poses.is_empty())));
        let out = Command::new(env!("CARGO_BIN_EXE_cleartrace"))
            .arg("validate")
            .arg(&f)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}: {}{}",
            f.display(),
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let out = Command::new(env!("CARGO_BIN_EXE_cleartrace"))
        .arg("inspect")
        .arg(dir().join("08-pear-l1-00-full.mcap"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(text.contains("termination planner_failure"), "{text}");
    assert!(
        text.contains("recorder's cause (format 1.0) planner_format_failure"),
        "{text}"
    );
    // A 1.0 simulation is not this build's: a divergence comes with the reason.
    let out = Command::new(env!("CARGO_BIN_EXE_cleartrace"))
        .arg("replay")
        .arg(dir().join("00-mug-l3-00-no-replan.mcap"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    if out.status.code() == Some(1) {
        assert!(
            text.contains("not expected to replay identically"),
            "{text}"
        );
    }
}

#[test]
fn a_cut_format_1_0_file_is_recovered_as_format_1_0() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(dir_path("08-pear-l1-00-full.mcap")).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let out = dir.path().join("recovered.mcap");
    let o = Command::new(env!("CARGO_BIN_EXE_cleartrace"))
        .arg("recover")
        .arg(&cut)
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(matches!(o.status.code(), Some(0 | 3)), "{text}");
    let ep = cleartrace_record::read_episode(&out).unwrap();
    assert_eq!(
        ep.header.format_version,
        FormatVersion { major: 1, minor: 0 }
    );
}

fn dir_path(name: &str) -> PathBuf {
    dir().join(name)
}

#[test]
fn format_1_0_files_get_the_taxonomy_of_this_build() {
    let cfg = TaxonomyConfig::default();
    let cause = |name: &str| {
        let ep = cleartrace_record::read_episode(dir().join(name)).unwrap();
        let (row, steps) = episode_rows(&ep, name, &cfg);
        // Nothing a 1.0 file does not record is made up.
        assert!(steps.iter().all(|s| s.obstacle_contact_ticks.is_none()
            && s.knockout_phase.is_none()
            && s.contacted_obstacles.is_empty()));
        (row.root_cause, row.root_cause_detail, row.hold_time_s)
    };
    // The grasp held the mug 2 s at 15 cm or more and an obstacle left, but
    // a 1.0 file has no poses to say which came first: no detail is made up.
    let (rc, detail, hold) = cause("00-mug-l3-00-no-replan.mcap");
    assert_eq!(rc.as_deref(), Some("obstacle_knocked_out"));
    assert!(hold.is_some_and(|h| h >= 1.99), "hold {hold:?}");
    assert_eq!(detail, None);
    let (rc, _, _) = cause("08-pear-l1-00-full.mcap");
    assert_eq!(rc.as_deref(), Some("planner_format_failure"));
    let (rc, _, _) = cause("success.mcap");
    assert_eq!(rc, None);
}
