//! The MLP runner against an independent numpy implementation, on the
//! committed random weights (`fixtures/policy/`, regenerated with
//! `python interop/policy_reference.py gen fixtures/policy/geograsp-random.safetensors`).

use std::path::PathBuf;
use std::process::Command;

use cleartrace_sim::geograsp::{Policy, OBS_DIM};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn observations() -> Vec<[f32; OBS_DIM]> {
    (0..6)
        .map(|k| {
            let mut o = [0.0f32; OBS_DIM];
            for (i, v) in o.iter_mut().enumerate() {
                *v = ((i as f32 * 0.37 + k as f32 * 1.3).sin()) * if i >= 54 { 0.3 } else { 1.0 };
            }
            o
        })
        .collect()
}

#[test]
fn the_runner_loads_the_weights_and_checks_shapes() {
    let p = Policy::load(&root().join("fixtures/policy/geograsp-random.safetensors")).unwrap();
    assert_eq!(
        p.layer_sizes(),
        vec![(59, 256), (256, 256), (256, 256), (256, 19)]
    );
    let a = p.forward(&observations()[0]);
    assert!(a.iter().all(|v| v.abs() <= 1.0));
    let q = [0.1f32; 19];
    let t = p.joint_targets(&observations()[0], &q);
    for i in 0..19 {
        assert!((t[i] - (q[i] + 0.05 * a[i])).abs() < 1e-7);
    }
    let bad = Policy::from_safetensors(b"\x10\x00\x00\x00\x00\x00\x00\x00{\"0.weight\":1}  ")
        .unwrap_err();
    assert!(
        bad.0.contains("\"0.weight\" is null, expected F32"),
        "{bad}"
    );
    let past = Policy::from_safetensors(b"\xff\x00\x00\x00\x00\x00\x00\x00{}").unwrap_err();
    assert!(past.0.contains("past the end"), "{past}");
    assert!(Policy::from_safetensors(&[0xff; 16]).is_err());
}

#[test]
fn the_forward_pass_matches_numpy() {
    if std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_some() {
        return;
    }
    let python = std::env::var("CLEARTRACE_PYTHON").unwrap_or_else(|_| "python3".into());
    let weights = root().join("fixtures/policy/geograsp-random.safetensors");
    let p = Policy::load(&weights).unwrap();
    let obs = observations();
    let dir = tempfile::tempdir().unwrap();
    let obs_file = dir.path().join("obs.json");
    let obs_json: Vec<Vec<f64>> = obs
        .iter()
        .map(|o| o.iter().map(|v| f64::from(*v)).collect())
        .collect();
    std::fs::write(&obs_file, serde_json::to_string(&obs_json).unwrap()).unwrap();
    let out = Command::new(&python)
        .arg(root().join("interop/policy_reference.py"))
        .arg("eval")
        .arg(&weights)
        .arg(&obs_file)
        .output();
    let out = out.unwrap_or_else(|e| {
        panic!("cannot run {python}: {e} (pip install -r interop/requirements.txt)")
    });
    assert!(out.status.success(), "numpy reference failed (pip install -r interop/requirements.txt, or set CLEARTRACE_PYTHON): {}", String::from_utf8_lossy(&out.stderr));
    let reference: Vec<Vec<f64>> = serde_json::from_slice(&out.stdout).unwrap();
    for (o, r) in obs.iter().zip(&reference) {
        let a = p.forward(o);
        for (x, y) in a.iter().zip(r) {
            assert!((f64::from(*x) - y).abs() < 2e-5, "rust {x} vs numpy {y}");
        }
    }
}
