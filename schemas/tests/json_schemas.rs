//! The committed JSON Schemas must equal the ones generated from the types.
//! So must the `.proto` text of the binary trajectory. Regenerate with `CLEARTRACE_BLESS=1 cargo test -p cleartrace-schemas --test json_schemas`.

use std::path::Path;

#[test]
fn committed_schemas_match_the_types() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("json");
    let bless = std::env::var_os("CLEARTRACE_BLESS").is_some();
    let mut stale = Vec::new();
    let mut expected_files = Vec::new();
    for (name, schema) in cleartrace_schemas::schema::all() {
        let file = format!("{name}.json");
        let path = dir.join(&file);
        let text = cleartrace_schemas::schema::render(&schema);
        if bless {
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::write(&path, &text).unwrap();
        } else if std::fs::read_to_string(&path).ok().as_deref() != Some(text.as_str()) {
            stale.push(file.clone());
        }
        expected_files.push(file);
    }
    let mut extra: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|f| f.ends_with(".json") && !expected_files.contains(f))
        .collect();
    extra.sort();
    assert!(
        stale.is_empty() && extra.is_empty(),
        "schemas/json is out of date (stale: {stale:?}, not generated: {extra:?}); \
         run `CLEARTRACE_BLESS=1 cargo test -p cleartrace-schemas --test json_schemas`"
    );
}

/// The `.proto` text of the binary trajectory (format 1.2) must equal the
/// one generated from the descriptor set written into every file.
#[test]
fn committed_proto_matches_the_descriptor() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("proto/cleartrace/trajectory.proto");
    let text = cleartrace_schemas::trajectory_pb::proto_text();
    if std::env::var_os("CLEARTRACE_BLESS").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, &text).unwrap();
    }
    assert_eq!(
        std::fs::read_to_string(&path).ok().as_deref(),
        Some(text.as_str()),
        "schemas/proto is out of date; run `CLEARTRACE_BLESS=1 cargo test -p cleartrace-schemas --test json_schemas`"
    );
}
