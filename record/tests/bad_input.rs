//! Untrusted files get specific errors that name the file, never a panic.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use cleartrace_record::synth::{self, SynthSpec};
use cleartrace_record::{read_episode, read_index, validate_file, RecordError, RecordOptions};

fn good_file(dir: &Path) -> PathBuf {
    let (header, steps, outcome) = synth::episode(&SynthSpec {
        steps: 4,
        ..Default::default()
    });
    let path = dir.join("good.mcap");
    let mut rec = RecordOptions::default().create(&path, &header).unwrap();
    for s in &steps {
        rec.write_step(s).unwrap();
    }
    rec.finish(&outcome).unwrap();
    path
}

type Edit<'a> = dyn FnMut(&str, u32, &[u8]) -> Vec<(String, String, u32, Vec<u8>)> + 'a;

/// Copies every message of `src` into `dst` through `edit`, which returns
/// (topic, schema name, sequence, data) for each message to write.
fn rewrite(src: &Path, dst: &Path, edit: &mut Edit<'_>) {
    let bytes = std::fs::read(src).unwrap();
    let mut w = mcap::WriteOptions::new()
        .create(std::io::BufWriter::new(std::fs::File::create(dst).unwrap()))
        .unwrap();
    let mut channels: BTreeMap<(String, String, String), u16> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        // Messages keep their channel's encodings (the trajectory is protobuf).
        let encoding = m.channel.message_encoding.clone();
        let schema_encoding = m.channel.schema.as_ref().unwrap().encoding.clone();
        for (topic, schema, seq, data) in edit(&m.channel.topic, m.sequence, &m.data) {
            let key = (topic.clone(), schema.clone(), encoding.clone());
            let cid = *channels.entry(key).or_insert_with(|| {
                let sid = w.add_schema(&schema, &schema_encoding, b"{}").unwrap();
                w.add_channel(sid, &topic, &encoding, &BTreeMap::new())
                    .unwrap()
            });
            let header = mcap::records::MessageHeader {
                channel_id: cid,
                sequence: seq,
                log_time: m.log_time,
                publish_time: m.log_time,
            };
            w.write_to_known_channel(&header, &data).unwrap();
        }
    }
    w.finish().unwrap();
}

fn schema_of(topic: &str) -> String {
    cleartrace_schemas::topics::schema_for_topic(topic)
        .unwrap_or("x")
        .to_string()
}

fn keep(topic: &str, seq: u32, data: &[u8]) -> Vec<(String, String, u32, Vec<u8>)> {
    vec![(topic.to_string(), schema_of(topic), seq, data.to_vec())]
}

#[test]
fn random_bytes_and_empty_files_are_named_errors() {
    let dir = tempfile::tempdir().unwrap();
    let mut state = 42u64;
    let noise: Vec<u8> = (0..10_000)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 33) as u8
        })
        .collect();
    for (name, bytes) in [("noise.mcap", noise), ("empty.mcap", Vec::new())] {
        let p = dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        let e = read_episode(&p).unwrap_err().to_string();
        assert!(e.contains(name), "{e}");
        assert!(read_index(&p).is_err());
        let v = validate_file(&p);
        assert!(
            !v.is_valid() && v.problems[0].contains(name),
            "{:?}",
            v.problems
        );
    }
}

#[test]
fn a_huge_length_field_is_not_allocated() {
    let dir = tempfile::tempdir().unwrap();
    let mut bytes = b"\x89MCAP0\r\n".to_vec();
    bytes.push(0x01); // header opcode
    bytes.extend_from_slice(&(1u64 << 63).to_le_bytes());
    bytes.extend_from_slice(&[0u8; 64]);
    let p = dir.path().join("huge.mcap");
    std::fs::write(&p, &bytes).unwrap();
    let e = read_episode(&p).unwrap_err().to_string();
    assert!(e.contains("huge.mcap"), "{e}");

    // The same inside a valid file: a chunk whose length claims 2^63 bytes.
    let good = std::fs::read(good_file(dir.path())).unwrap();
    let chunk_at = good
        .windows(1)
        .enumerate()
        .skip(8)
        .find(|(_, w)| w[0] == 0x06)
        .map(|(i, _)| i)
        .unwrap();
    let mut bad = good.clone();
    bad[chunk_at + 1..chunk_at + 9].copy_from_slice(&(1u64 << 63).to_le_bytes());
    std::fs::write(&p, &bad).unwrap();
    match read_episode(&p) {
        Ok(ep) => assert!(ep.is_damaged()),
        Err(e) => assert!(e.to_string().contains("huge.mcap")),
    }
}

/// The chunk records (opcode 0x06) of a file, as (offset, body length),
/// found by walking the record stream up to the data end or the footer.
fn chunks(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut at = 8;
    while at + 9 <= bytes.len() {
        let op = bytes[at];
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        if op == 0x06 {
            out.push((at, len));
        }
        if op == 0x0f || op == 0x02 {
            break; // data end, footer
        }
        at += 9 + len;
    }
    out
}

#[test]
fn a_bad_chunk_crc_skips_that_chunk_and_keeps_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let path = good_file(dir.path());
    let bytes = std::fs::read(&path).unwrap();
    let offsets = chunks(&bytes);
    assert!(offsets.len() >= 4, "{offsets:?}");
    // Chunks: schemas and channels, the header, then one per step. Corrupt
    // the CRC field (after start time, end time, size) of step 1's chunk.
    let (off, _) = offsets[3];
    let crc_at = off + 9 + 8 + 8 + 8;
    let mut bad = bytes.clone();
    bad[crc_at] ^= 0xff;
    let p = dir.path().join("crc.mcap");
    std::fs::write(&p, &bad).unwrap();
    let ep = read_episode(&p).unwrap();
    let d = ep.report.damage.clone().unwrap();
    assert!(d.contains("CRC mismatch"), "{d}");
    assert_eq!(
        ep.steps.iter().map(|s| s.step()).collect::<Vec<_>>(),
        vec![0, 2, 3]
    );
    let v = validate_file(&p);
    assert!(
        v.problems
            .iter()
            .any(|p| p.contains("step 2 follows step 0 (step 1 is missing)")),
        "{:?}",
        v.problems
    );
}

#[test]
fn a_wrong_or_missing_schema_is_reported_per_topic() {
    let dir = tempfile::tempdir().unwrap();
    let good = good_file(dir.path());
    let p = dir.path().join("schema.mcap");
    rewrite(&good, &p, &mut |topic, seq, data| {
        let schema = if topic == "/cleartrace/step/action" {
            "my.Action".to_string()
        } else {
            schema_of(topic)
        };
        vec![(topic.to_string(), schema, seq, data.to_vec())]
    });
    let v = validate_file(&p);
    assert!(
        v.problems.iter().any(|p| p.contains(
            "/cleartrace/step/action: schema \"my.Action\", expected \"cleartrace.StepAction\""
        )),
        "{:?}",
        v.problems
    );
}

#[test]
fn a_channel_without_a_schema_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    let good = std::fs::read(good_file(dir.path())).unwrap();
    let p = dir.path().join("noschema.mcap");
    let mut w = mcap::WriteOptions::new()
        .create(std::io::BufWriter::new(std::fs::File::create(&p).unwrap()))
        .unwrap();
    let mut channels: BTreeMap<String, u16> = BTreeMap::new();
    for m in mcap::MessageStream::new(&good).unwrap() {
        let m = m.unwrap();
        let topic = m.channel.topic.clone();
        let encoding = m.channel.message_encoding.clone();
        let schema_encoding = m.channel.schema.as_ref().unwrap().encoding.clone();
        let cid = *channels.entry(topic.clone()).or_insert_with(|| {
            // Schema id 0: "no schema". The step actions lose theirs.
            let sid = if topic == "/cleartrace/step/action" {
                0
            } else {
                w.add_schema(&schema_of(&topic), &schema_encoding, b"{}")
                    .unwrap()
            };
            w.add_channel(sid, &topic, &encoding, &BTreeMap::new())
                .unwrap()
        });
        let h = mcap::records::MessageHeader {
            channel_id: cid,
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.log_time,
        };
        w.write_to_known_channel(&h, &m.data).unwrap();
    }
    w.finish().unwrap();
    drop(w);
    let v = validate_file(&p);
    assert!(
        v.problems.iter().any(|p| p
            .contains("/cleartrace/step/action: schema \"\", expected \"cleartrace.StepAction\"")),
        "{:?}",
        v.problems
    );
}

#[test]
fn messages_out_of_order_and_missing_steps_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let good = good_file(dir.path());
    let p = dir.path().join("missing.mcap");
    rewrite(&good, &p, &mut |topic, seq, data| {
        if topic.starts_with("/cleartrace/step/") && seq == 1 {
            vec![]
        } else {
            keep(topic, seq, data)
        }
    });
    let v = validate_file(&p);
    assert!(
        v.problems
            .iter()
            .any(|p| p.contains("step 1 is incomplete")),
        "{:?}",
        v.problems
    );

    let p = dir.path().join("order.mcap");
    let mut held: Vec<(String, String, u32, Vec<u8>)> = Vec::new();
    rewrite(&good, &p, &mut |topic, seq, data| {
        // Hold back step 1's outcome until after step 2's messages.
        if topic == "/cleartrace/step/outcome" && seq == 1 {
            held = keep(topic, seq, data);
            vec![]
        } else if topic == "/cleartrace/step/outcome" && seq == 2 {
            let mut out = keep(topic, seq, data);
            out.append(&mut held);
            out
        } else {
            keep(topic, seq, data)
        }
    });
    let v = validate_file(&p);
    assert!(
        v.problems
            .iter()
            .any(|p| p.contains("a message of step 1 comes after step 2")),
        "{:?}",
        v.problems
    );
}

#[test]
fn a_newer_major_version_is_refused_and_an_older_minor_read() {
    let dir = tempfile::tempdir().unwrap();
    let good = good_file(dir.path());
    for (version, ok) in [("2.0", false), ("1.9", true)] {
        let p = dir.path().join(format!("v{version}.mcap"));
        rewrite(&good, &p, &mut |topic, seq, data| {
            if topic == "/cleartrace/episode" {
                let mut v: serde_json::Value = serde_json::from_slice(data).unwrap();
                v["format_version"] = version.into();
                v["a_field_from_the_future"] = 1.into();
                vec![(
                    topic.to_string(),
                    schema_of(topic),
                    seq,
                    serde_json::to_vec(&v).unwrap(),
                )]
            } else {
                keep(topic, seq, data)
            }
        });
        match read_episode(&p) {
            Ok(ep) => {
                assert!(ok, "{version} should be refused");
                assert_eq!(ep.steps.len(), 4);
            }
            Err(e) => {
                assert!(!ok, "{version} should be read: {e}");
                assert!(matches!(e, RecordError::Version { .. }));
                assert!(
                    e.to_string()
                        .contains("2.0 is newer than this build supports"),
                    "{e}"
                );
            }
        }
    }
}

#[test]
fn a_message_that_does_not_match_its_schema_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let good = good_file(dir.path());
    let p = dir.path().join("badmsg.mcap");
    rewrite(&good, &p, &mut |topic, seq, data| {
        if topic == "/cleartrace/step/trajectory" && seq == 2 {
            vec![(
                topic.to_string(),
                schema_of(topic),
                seq,
                br#"{"step": 2, "samples": "lots"}"#.to_vec(),
            )]
        } else {
            keep(topic, seq, data)
        }
    });
    let v = validate_file(&p);
    assert!(
        v.problems.iter().any(|p| p.starts_with(
            "[schema] /cleartrace/step/trajectory message 2: does not match its schema"
        )),
        "{:?}",
        v.problems
    );
}

/// The file with step 1's chunk stored uncompressed, its records passed
/// through `edit` first (the CRC cleared, so it is not checked).
fn with_plain_chunk(path: &Path, out: &Path, edit: impl Fn(&mut Vec<u8>)) {
    let bytes = std::fs::read(path).unwrap();
    // Schemas and channels, the header, then one chunk per step.
    let (off, len) = chunks(&bytes)[3];
    let body = &bytes[off + 9..off + 9 + len];
    let times = &body[..16];
    let size = u64::from_le_bytes(body[16..24].try_into().unwrap()) as usize;
    let clen = u32::from_le_bytes(body[28..32].try_into().unwrap()) as usize;
    assert_eq!(&body[32..32 + clen], b"zstd");
    let data = &body[32 + clen + 8..];
    let mut records = zstd::bulk::decompress(data, size).unwrap();
    edit(&mut records);
    let mut chunk = times.to_vec();
    chunk.extend_from_slice(&(records.len() as u64).to_le_bytes());
    chunk.extend_from_slice(&0u32.to_le_bytes());
    chunk.extend_from_slice(&0u32.to_le_bytes());
    chunk.extend_from_slice(&(records.len() as u64).to_le_bytes());
    chunk.extend_from_slice(&records);
    let mut file = bytes[..off].to_vec();
    file.push(0x06);
    file.extend_from_slice(&(chunk.len() as u64).to_le_bytes());
    file.extend_from_slice(&chunk);
    file.extend_from_slice(&bytes[off + 9 + len..]);
    std::fs::write(out, file).unwrap();
}

#[test]
fn a_record_that_runs_past_its_chunk_is_named_and_the_other_chunks_are_read() {
    let dir = tempfile::tempdir().unwrap();
    let path = good_file(dir.path());
    // Stored uncompressed and intact: every step reads.
    let plain = dir.path().join("plain.mcap");
    with_plain_chunk(&path, &plain, |_| {});
    let ep = read_episode(&plain).unwrap();
    assert_eq!(
        ep.steps.iter().map(|s| s.step()).collect::<Vec<_>>(),
        vec![0, 1, 2, 3]
    );
    // The chunk's first record claims far more bytes than the chunk holds.
    for claimed in [1u64 << 40, u64::MAX] {
        let bad = dir.path().join("past.mcap");
        with_plain_chunk(&path, &bad, |r| {
            r[1..9].copy_from_slice(&claimed.to_le_bytes())
        });
        let ep = read_episode(&bad).unwrap();
        let d = ep.report.damage.clone().unwrap();
        assert!(d.contains("runs past the chunk's end"), "{d}");
        assert_eq!(
            ep.steps.iter().map(|s| s.step()).collect::<Vec<_>>(),
            vec![0, 2, 3]
        );
        assert!(!validate_file(&bad).is_valid());
    }
    // A chunk that ends inside a record's length field, after the step's
    // records: the step is kept, the damage named.
    let cut = dir.path().join("cut.mcap");
    with_plain_chunk(&path, &cut, |r| r.extend_from_slice(&[0x05, 1, 0]));
    let ep = read_episode(&cut).unwrap();
    let d = ep.report.damage.clone().unwrap();
    assert!(d.contains("runs past the chunk's end"), "{d}");
    assert_eq!(ep.steps.len(), 4);
}
