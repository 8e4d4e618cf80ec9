//! Copying an episode file record by record through an editor: for files
//! the recorder would refuse to write (an index or attachment that
//! disagrees with the messages, a hash that does not match), as the tests
//! of `validate` and `replay` need them.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use cleartrace_schemas::{topics, trajectory_pb};
use mcap::records::{MessageHeader, Metadata, Record};
use mcap::{Attachment, WriteOptions};

use crate::error::{io_err, mcap_err, RecordError, Result};
use crate::write::schema_texts;

/// What [`rewrite`] lets change. Every method keeps the record by default;
/// returning `None` drops it.
pub trait Editor {
    /// A message's JSON bytes, with its topic and step (the MCAP sequence).
    /// A protobuf trajectory (format 1.2) is given, and copied, as JSON.
    fn message(&mut self, topic: &str, sequence: u32, data: Vec<u8>) -> Option<Vec<u8>> {
        let _ = (topic, sequence);
        Some(data)
    }
    /// An attachment's bytes (`scene.json`).
    fn attachment(&mut self, name: &str, data: Vec<u8>) -> Option<Vec<u8>> {
        let _ = name;
        Some(data)
    }
    /// A metadata record's entries (`cleartrace.index`).
    fn metadata(
        &mut self,
        name: &str,
        entries: BTreeMap<String, String>,
    ) -> Option<BTreeMap<String, String>> {
        let _ = name;
        Some(entries)
    }
}

/// Copies the episode file `src` to `dst` through `editor`: schemas,
/// channels, messages in order (a chunk per step, as the recorder writes
/// them), attachments and metadata. The summary is written anew.
pub fn rewrite(src: &Path, dst: &Path, editor: &mut dyn Editor) -> Result<()> {
    let bytes = std::fs::read(src).map_err(io_err(src))?;
    let file = File::create(dst).map_err(io_err(dst))?;
    let mut w = WriteOptions::new()
        .profile(topics::PROFILE)
        .compression(Some(mcap::Compression::Zstd))
        .create(BufWriter::new(file))
        .map_err(|e| mcap_err(dst, e))?;
    let mut schemas: BTreeMap<u16, (String, String, Vec<u8>)> = BTreeMap::new();
    let mut channels: BTreeMap<u16, (u16, String, bool)> = BTreeMap::new();
    let records = mcap::read::ChunkFlattener::new(&bytes).map_err(|e| mcap_err(src, e))?;
    for rec in records {
        match rec.map_err(|e| mcap_err(src, e))? {
            Record::Schema { header, data } => {
                let schema = if header.encoding == trajectory_pb::ENCODING
                    && header.name == trajectory_pb::SCHEMA_NAME
                {
                    // The editor sees JSON: a protobuf trajectory is copied
                    // as the JSON trajectory every reader also accepts.
                    let text = schema_texts()
                        .get(trajectory_pb::SCHEMA_NAME)
                        .cloned()
                        .unwrap_or_default();
                    (header.name, "jsonschema".into(), text.into_bytes())
                } else {
                    (header.name, header.encoding, data.into_owned())
                };
                schemas.entry(header.id).or_insert(schema);
            }
            Record::Channel(c) => {
                if channels.contains_key(&c.id) {
                    continue; // repeated in the summary
                }
                let sid = match schemas.get(&c.schema_id) {
                    Some((name, enc, data)) => w
                        .add_schema(name, enc, data)
                        .map_err(|e| mcap_err(dst, e))?,
                    None => 0,
                };
                let binary =
                    c.topic == topics::TRAJECTORY && c.message_encoding == trajectory_pb::ENCODING;
                let encoding = if binary { "json" } else { &c.message_encoding };
                let cid = w
                    .add_channel(sid, &c.topic, encoding, &c.metadata)
                    .map_err(|e| mcap_err(dst, e))?;
                channels.insert(c.id, (cid, c.topic, binary));
            }
            Record::Message { header, data } => {
                let Some((cid, topic, binary)) = channels.get(&header.channel_id) else {
                    continue;
                };
                let data = if *binary {
                    let t =
                        trajectory_pb::decode(&data).map_err(|message| RecordError::Invalid {
                            path: src.to_path_buf(),
                            message: format!("{topic} message {}: {message}", header.sequence),
                        })?;
                    serde_json::to_vec(&t).map_err(|e| RecordError::Invalid {
                        path: src.to_path_buf(),
                        message: e.to_string(),
                    })?
                } else {
                    data.into_owned()
                };
                let Some(data) = editor.message(topic, header.sequence, data) else {
                    continue;
                };
                let h = MessageHeader {
                    channel_id: *cid,
                    ..header
                };
                w.write_to_known_channel(&h, &data)
                    .map_err(|e| mcap_err(dst, e))?;
                if topic == topics::OUTCOME {
                    w.flush().map_err(|e| mcap_err(dst, e))?;
                }
            }
            Record::Attachment { header, data, .. } => {
                if let Some(data) = editor.attachment(&header.name, data.into_owned()) {
                    w.attach(&Attachment {
                        log_time: header.log_time,
                        create_time: header.create_time,
                        name: header.name,
                        media_type: header.media_type,
                        data: data.into(),
                    })
                    .map_err(|e| mcap_err(dst, e))?;
                }
            }
            Record::Metadata(m) => {
                if let Some(metadata) = editor.metadata(&m.name, m.metadata) {
                    w.write_metadata(&Metadata {
                        name: m.name,
                        metadata,
                    })
                    .map_err(|e| mcap_err(dst, e))?;
                }
            }
            _ => {}
        }
    }
    w.finish().map_err(|e| mcap_err(dst, e))?;
    Ok(())
}
