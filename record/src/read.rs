use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use base64::Engine as _;
use cleartrace_schemas::foxglove::{CompressedImage, FrameTransforms, Log, RawImage, SceneUpdate};
use cleartrace_schemas::{
    topics, trajectory_pb, AbsentPart, EpisodeHeader, EpisodeIndex, EpisodeOutcome, FormatVersion,
    Image, ImageFormat, Observation, Prompt, StepAction, StepOutcome, StepRecord, StepSummary,
    Trajectory, VlmExchange,
};
use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
use serde::de::DeserializeOwned;

use crate::error::{describe_mcap_error, io_err, RecordError, Result};

/// Limits for reading untrusted files.
#[derive(Debug, Clone)]
pub struct ReadOptions {
    /// Largest record (or decompressed chunk) accepted; a length field above
    /// it is reported as corruption instead of being allocated.
    pub record_length_limit: usize,
    /// Check chunk CRCs.
    pub validate_crcs: bool,
    /// Decode the Foxglove view topics (`/tf`, `/scene`, `/log`) against
    /// their schemas. They are views the writer derives from the step
    /// messages and no part of the episode, so a read skips them by
    /// default; `validate` checks them.
    pub check_views: bool,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            record_length_limit: 256 * 1024 * 1024,
            validate_crcs: true,
            check_views: false,
        }
    }
}

/// What reading a file found besides the episode itself.
#[derive(Debug, Clone, Default)]
pub struct ReadReport {
    /// Why reading stopped before the end of the file (truncation, corruption).
    pub damage: Option<String>,
    /// Content problems: undecodable messages, wrong schemas, order, gaps.
    pub problems: Vec<String>,
    /// Messages read per topic.
    pub topic_counts: BTreeMap<String, u64>,
    /// Schema name and encoding of every channel, by topic.
    pub channels: BTreeMap<String, (String, String, String)>,
    pub chunks: u32,
    pub messages: u64,
    /// Attachments: name and bytes.
    pub attachments: Vec<(String, Vec<u8>)>,
    /// Metadata records: name and entries.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Steps of which some parts were read but not all, with the missing topics.
    pub incomplete_steps: Vec<(u32, Vec<&'static str>)>,
    pub saw_footer: bool,
    pub file_bytes: u64,
    /// Fields the schemas do not define, as `topic: path`, each once
    /// (at most [`MAX_UNKNOWN_FIELDS`]). Readers ignore them.
    pub unknown_fields: BTreeSet<String>,
}

/// At most this many distinct unknown fields are kept per file.
pub const MAX_UNKNOWN_FIELDS: usize = 50;

/// A decoded episode: every complete planning step, in order.
#[derive(Debug, Clone)]
pub struct Episode {
    pub path: PathBuf,
    pub header: EpisodeHeader,
    pub steps: Vec<StepRecord>,
    pub outcome: Option<EpisodeOutcome>,
    pub report: ReadReport,
}

impl Episode {
    /// Whether the file ended or broke before its end.
    pub fn is_damaged(&self) -> bool {
        self.report.damage.is_some()
    }

    /// The index `inspect` shows, rebuilt from the steps.
    pub fn index(&self) -> EpisodeIndex {
        EpisodeIndex {
            header: self.header.clone(),
            steps: self
                .steps
                .iter()
                .map(|s| StepSummary {
                    step: s.step(),
                    action: s.action.display(),
                    success: s.outcome.feedback.success,
                    error: s.outcome.feedback.error,
                    t_end_ns: s.outcome.t_end_ns,
                })
                .collect(),
            outcome: self.outcome.clone(),
        }
    }
}

#[derive(Default)]
struct PartialStep {
    observation: Option<Observation>,
    image: Option<Vec<u8>>,
    depth: Option<Vec<u8>>,
    prompt: Option<Prompt>,
    vlm: Option<VlmExchange>,
    action: Option<StepAction>,
    trajectory: Option<Trajectory>,
    outcome: Option<StepOutcome>,
}

impl PartialStep {
    fn missing(&self) -> Vec<&'static str> {
        let mut m = Vec::new();
        if self.observation.is_none() {
            m.push(topics::OBSERVATION);
        }
        let image_absent = self
            .observation
            .as_ref()
            .is_some_and(|o| o.is_absent(AbsentPart::Image));
        if self.image.is_none() && !image_absent {
            m.push(topics::CAMERA_RGB);
        }
        if self.prompt.is_none() {
            m.push(topics::PROMPT);
        }
        if self.vlm.is_none() {
            m.push(topics::VLM);
        }
        if self.action.is_none() {
            m.push(topics::ACTION);
        }
        if self.trajectory.is_none() {
            m.push(topics::TRAJECTORY);
        }
        if self.outcome.is_none() {
            m.push(topics::OUTCOME);
        }
        if let Some(obs) = &self.observation {
            if obs.depth.is_some() && self.depth.is_none() {
                m.push(topics::CAMERA_DEPTH);
            }
        }
        m
    }

    fn into_record(self) -> Option<StepRecord> {
        let observation = self.observation?;
        let data = match self.image {
            Some(d) => d,
            // An absent image has no message; its placeholder references zero bytes.
            None if observation.is_absent(AbsentPart::Image) => Vec::new(),
            None => return None,
        };
        let image = Image {
            format: observation.image.format,
            width: observation.image.width,
            height: observation.image.height,
            data,
        };
        let depth = match (&observation.depth, self.depth) {
            (Some(r), Some(data)) => Some(Image {
                format: ImageFormat::Depth32F,
                width: r.width,
                height: r.height,
                data,
            }),
            (None, _) => None,
            (Some(_), None) => return None,
        };
        Some(StepRecord {
            observation,
            image,
            depth,
            prompt: self.prompt?,
            vlm: self.vlm?,
            action: self.action?,
            trajectory: self.trajectory?,
            outcome: self.outcome?,
        })
    }
}

struct Channel {
    topic: String,
    schema_name: String,
    encoding: String,
}

struct Scan {
    schemas: BTreeMap<u16, (String, String)>,
    channels: BTreeMap<u16, Channel>,
    header: Option<EpisodeHeader>,
    header_error: Option<RecordError>,
    outcome: Option<EpisodeOutcome>,
    steps: BTreeMap<u32, PartialStep>,
    current_step: u32,
    last_log_time: BTreeMap<u16, u64>,
    first_message_seen: bool,
    report: ReadReport,
    path: PathBuf,
    limit: usize,
    validate_crcs: bool,
    check_views: bool,
    /// One zstd context and one buffer for every chunk of the file, instead
    /// of a context and an allocation per chunk.
    unzstd: Option<zstd::bulk::Decompressor<'static>>,
    chunk_buf: Vec<u8>,
}

const MAX_PROBLEMS: usize = 200;

impl Scan {
    /// A problem, tagged with the rule of `docs/FORMAT.md` ("Validity") it breaks.
    fn problem(&mut self, rule: &str, p: String) {
        if self.report.problems.len() < MAX_PROBLEMS {
            self.report.problems.push(format!("[{rule}] {p}"));
        } else if self.report.problems.len() == MAX_PROBLEMS {
            self.report
                .problems
                .push("... further problems not listed".into());
        }
    }

    fn decode<T: DeserializeOwned>(&mut self, topic: &str, seq: u32, data: &[u8]) -> Option<T> {
        let mut de = serde_json::Deserializer::from_slice(data);
        let mut unknown = Vec::new();
        let decoded = serde_ignored::deserialize(&mut de, |path| unknown.push(path.to_string()))
            .and_then(|v| de.end().map(|()| v));
        self.unknown(topic, unknown);
        match decoded {
            Ok(v) => Some(v),
            Err(e) => {
                self.problem(
                    "schema",
                    format!("{topic} message {seq}: does not match its schema: {e}"),
                );
                None
            }
        }
    }

    fn unknown(&mut self, topic: &str, paths: Vec<String>) {
        for p in paths {
            if self.report.unknown_fields.len() >= MAX_UNKNOWN_FIELDS {
                return;
            }
            self.report.unknown_fields.insert(format!("{topic}: {p}"));
        }
    }

    fn record(&mut self, rec: Record<'_>) {
        match rec {
            Record::Schema { header, .. } => {
                self.schemas
                    .insert(header.id, (header.name, header.encoding));
            }
            Record::Channel(c) => {
                let (schema_name, schema_encoding) = match self.schemas.get(&c.schema_id) {
                    Some(s) => s.clone(),
                    None if c.schema_id == 0 => (String::new(), String::new()),
                    None => {
                        self.problem(
                            "mcap",
                            format!(
                                "channel {} references schema {}, which is not defined",
                                c.topic, c.schema_id
                            ),
                        );
                        (String::new(), String::new())
                    }
                };
                self.report.channels.insert(
                    c.topic.clone(),
                    (
                        schema_name.clone(),
                        schema_encoding,
                        c.message_encoding.clone(),
                    ),
                );
                self.channels.insert(
                    c.id,
                    Channel {
                        topic: c.topic,
                        schema_name,
                        encoding: c.message_encoding,
                    },
                );
            }
            Record::Message { header, data } => self.message(header, &data),
            Record::Chunk { header, data } => self.chunk(header, &data),
            Record::Attachment { header, data, .. } => self
                .report
                .attachments
                .push((header.name, data.into_owned())),
            Record::Metadata(m) => self.report.metadata.push((m.name, m.metadata)),
            Record::Footer(_) => self.report.saw_footer = true,
            _ => {}
        }
    }

    /// Decompresses a chunk itself (bounded by the record limit, CRC checked)
    /// so that one damaged chunk is skipped instead of ending the read.
    fn chunk(&mut self, header: mcap::records::ChunkHeader, data: &[u8]) {
        self.report.chunks += 1;
        let at = self.report.chunks;
        let size = header.uncompressed_size;
        if size > self.limit as u64 {
            return self.damage(format!(
                "chunk {at} claims {size} uncompressed bytes, over the {} byte limit",
                self.limit
            ));
        }
        let mut buf = std::mem::take(&mut self.chunk_buf);
        let bytes: &[u8] = match header.compression.as_str() {
            "" => data,
            "zstd" => {
                buf.clear();
                buf.reserve(size as usize);
                let unzstd = match self.unzstd.as_mut() {
                    Some(d) => d,
                    None => match zstd::bulk::Decompressor::new() {
                        Ok(d) => self.unzstd.insert(d),
                        Err(e) => return self.damage(format!("chunk {at}: no zstd context: {e}")),
                    },
                };
                if let Err(e) = unzstd.decompress_to_buffer(data, &mut buf) {
                    self.chunk_buf = buf;
                    return self.damage(format!("chunk {at} does not decompress: {e}"));
                }
                &buf
            }
            other => return self.damage(format!("chunk {at} is compressed with {other:?}, which this build does not read (zstd or none)")),
        };
        self.chunk_records(at, size, header.uncompressed_crc, bytes);
        self.chunk_buf = buf;
    }

    /// The records of a decompressed chunk, read in place.
    fn chunk_records(&mut self, at: u32, size: u64, stored_crc: u32, bytes: &[u8]) {
        if bytes.len() as u64 != size {
            return self.damage(format!(
                "chunk {at} holds {} bytes, its header says {size}",
                bytes.len()
            ));
        }
        if self.validate_crcs && stored_crc != 0 {
            let crc = crc32fast::hash(bytes);
            if crc != stored_crc {
                return self.damage(format!(
                    "chunk {at} CRC mismatch (stored {stored_crc:08x}, computed {crc:08x}): its messages were skipped"
                ));
            }
        }
        // A chunk's records are an opcode, a little-endian u64 length and
        // that many bytes each; `mcap::parse_record` borrows from them,
        // where mcap's own chunk reader copies every record.
        let mut rest = bytes;
        while !rest.is_empty() {
            let Some((&opcode, after)) = rest.split_first() else {
                break;
            };
            let len = after
                .get(..8)
                .map(|l| u64::from_le_bytes(l.try_into().expect("8 bytes")));
            let Some(body) = len
                .and_then(|l| usize::try_from(l).ok())
                .and_then(|l| after.get(8..8usize.checked_add(l)?))
            else {
                return self.damage(format!(
                    "chunk {at} holds a malformed record: a record of opcode {opcode:#04x} runs past the chunk's end"
                ));
            };
            rest = &after[8 + body.len()..];
            match mcap::parse_record(opcode, body) {
                Ok(r) => self.record(r),
                Err(e) => {
                    return self.damage(format!(
                        "chunk {at} holds a malformed record: {}",
                        describe_mcap_error(&e)
                    ))
                }
            }
        }
    }

    fn damage(&mut self, d: String) {
        if self.report.damage.is_none() {
            self.report.damage = Some(d);
        } else {
            self.problem("mcap", format!("damaged: {d}"));
        }
    }

    fn message(&mut self, h: mcap::records::MessageHeader, data: &[u8]) {
        self.report.messages += 1;
        let Some(ch) = self.channels.get(&h.channel_id) else {
            self.problem(
                "mcap",
                format!(
                    "message {} on channel {}, which is not defined",
                    h.sequence, h.channel_id
                ),
            );
            return;
        };
        let topic = ch.topic.clone();
        *self.report.topic_counts.entry(topic.clone()).or_default() += 1;
        // Every topic is JSON; the trajectory may also be protobuf columns
        // (format 1.2, docs/FORMAT.md "Trajectories").
        let binary = topic == topics::TRAJECTORY && ch.encoding == trajectory_pb::ENCODING;
        if ch.encoding != "json" && !binary {
            let enc = ch.encoding.clone();
            let expected = if topic == topics::TRAJECTORY {
                "\"json\" or \"protobuf\""
            } else {
                "\"json\""
            };
            self.problem(
                "schema",
                format!("{topic}: message encoding {enc:?}, expected {expected}"),
            );
            return;
        }
        match topics::schema_for_topic(&topic) {
            Some(expected) if expected != ch.schema_name => {
                let found = ch.schema_name.clone();
                self.problem(
                    "schema",
                    format!("{topic}: schema {found:?}, expected {expected:?}"),
                );
                return;
            }
            _ => {}
        }
        if let Some(&last) = self.last_log_time.get(&h.channel_id) {
            if h.log_time < last {
                self.problem(
                    "times",
                    format!(
                        "{topic} message {}: log time goes backwards ({} < {last})",
                        h.sequence, h.log_time
                    ),
                );
            }
        }
        self.last_log_time.insert(h.channel_id, h.log_time);

        let first = !self.first_message_seen;
        self.first_message_seen = true;
        if topic == topics::EPISODE {
            if !first {
                self.problem(
                    "header",
                    "the episode header is not the first message".into(),
                );
            }
            if self.header.is_some() {
                self.problem("header", "more than one episode header".into());
                return;
            }
            self.read_header(data);
            return;
        }
        if first {
            self.problem(
                "header",
                format!("the first message is on {topic}, not {}", topics::EPISODE),
            );
        }
        let seq = h.sequence;
        match topic.as_str() {
            topics::EPISODE_OUTCOME => {
                if self.outcome.is_some() {
                    self.problem("outcome", "more than one episode outcome".into());
                }
                self.outcome = self.decode(&topic, seq, data);
            }
            topics::TF | topics::SCENE | topics::LOG if !self.check_views => {}
            topics::TF => {
                let _: Option<FrameTransforms> = self.decode(&topic, seq, data);
            }
            topics::SCENE => {
                let _: Option<SceneUpdate> = self.decode(&topic, seq, data);
            }
            topics::LOG => {
                let _: Option<Log> = self.decode(&topic, seq, data);
            }
            t if t.starts_with("/cleartrace/step/")
                || t == topics::CAMERA_RGB
                || t == topics::CAMERA_DEPTH =>
            {
                self.step_part(&topic, seq, data, binary)
            }
            _ => {} // Other topics are allowed and ignored.
        }
    }

    fn read_header(&mut self, data: &[u8]) {
        let value: serde_json::Value = match serde_json::from_slice(data) {
            Ok(v) => v,
            Err(e) => {
                self.header_error = Some(RecordError::NotAnEpisode {
                    path: self.path.clone(),
                    message: format!("episode header is not JSON: {e}"),
                });
                return;
            }
        };
        let version = value
            .get("format_version")
            .and_then(|v| v.as_str())
            .map(str::parse::<FormatVersion>);
        match version {
            Some(Ok(v)) => {
                if let Err(e) = v.check_readable() {
                    self.header_error = Some(RecordError::Version {
                        path: self.path.clone(),
                        message: e.to_string(),
                    });
                    return;
                }
            }
            Some(Err(e)) => {
                self.header_error = Some(RecordError::Version {
                    path: self.path.clone(),
                    message: e.to_string(),
                });
                return;
            }
            None => {
                self.header_error = Some(RecordError::NotAnEpisode {
                    path: self.path.clone(),
                    message: "episode header has no format_version".into(),
                });
                return;
            }
        }
        let mut unknown = Vec::new();
        let decoded = serde_ignored::deserialize(value, |path| unknown.push(path.to_string()));
        self.unknown(topics::EPISODE, unknown);
        match decoded {
            Ok(h) => self.header = Some(h),
            Err(e) => {
                self.header_error = Some(RecordError::NotAnEpisode {
                    path: self.path.clone(),
                    message: format!("episode header does not match its schema: {e}"),
                })
            }
        }
    }

    /// Decodes a protobuf trajectory (format 1.2).
    fn decode_binary_trajectory(&mut self, seq: u32, data: &[u8]) -> Option<Trajectory> {
        match trajectory_pb::decode(data) {
            Ok(t) => Some(t),
            Err(e) => {
                self.problem(
                    "schema",
                    format!(
                        "{} message {seq}: does not match its schema: {e}",
                        topics::TRAJECTORY
                    ),
                );
                None
            }
        }
    }

    fn step_part(&mut self, topic: &str, seq: u32, data: &[u8], binary: bool) {
        // Every step message carries its step index in the MCAP sequence
        // field; the cleartrace messages also carry it as `step`.
        let step = seq;
        if step < self.current_step {
            self.problem(
                "steps",
                format!(
                    "{topic}: a message of step {step} comes after step {}",
                    self.current_step
                ),
            );
        }
        self.current_step = self.current_step.max(step);
        macro_rules! put {
            ($field:ident, $ty:ty) => {
                put!($field, self.decode::<$ty>(topic, seq, data))
            };
            ($field:ident, $decoded:expr) => {{
                if let Some(v) = $decoded {
                    if v.step != step {
                        self.problem(
                            "steps",
                            format!("{topic}: message sequence {seq} holds step {}", v.step),
                        );
                    }
                    let slot = &mut self.steps.entry(step).or_default().$field;
                    if slot.is_some() {
                        self.problem(
                            "steps",
                            format!("step {step}: more than one {topic} message"),
                        );
                    } else {
                        *slot = Some(v);
                    }
                }
            }};
        }
        match topic {
            topics::OBSERVATION => put!(observation, Observation),
            topics::PROMPT => put!(prompt, Prompt),
            topics::VLM => put!(vlm, VlmExchange),
            topics::ACTION => put!(action, StepAction),
            topics::TRAJECTORY if binary => {
                put!(trajectory, self.decode_binary_trajectory(seq, data))
            }
            topics::TRAJECTORY => put!(trajectory, Trajectory),
            topics::OUTCOME => put!(outcome, StepOutcome),
            topics::CAMERA_RGB | topics::CAMERA_DEPTH => {
                let b64 = if topic == topics::CAMERA_RGB {
                    self.decode::<CompressedImage>(topic, seq, data)
                        .map(|m| m.data)
                } else {
                    self.decode::<RawImage>(topic, seq, data).map(|m| m.data)
                };
                let Some(b64) = b64 else { return };
                match base64::engine::general_purpose::STANDARD.decode(b64.as_bytes()) {
                    Ok(bytes) => {
                        let entry = self.steps.entry(step).or_default();
                        let slot = if topic == topics::CAMERA_RGB {
                            &mut entry.image
                        } else {
                            &mut entry.depth
                        };
                        if slot.is_some() {
                            self.problem(
                                "steps",
                                format!("step {step}: more than one {topic} message"),
                            );
                        } else {
                            *slot = Some(bytes);
                        }
                    }
                    Err(e) => self.problem(
                        "schema",
                        format!("{topic} message {seq}: image data is not base64: {e}"),
                    ),
                }
            }
            other => self.problem("schema", format!("{other}: unknown step topic")),
        }
    }
}

/// The least a read of the file asks of the system at once.
const READ_AHEAD: usize = 256 << 10;

/// Reads an episode with the default limits. See [`read_episode_with`].
pub fn read_episode(path: impl AsRef<Path>) -> Result<Episode> {
    read_episode_with(path, &ReadOptions::default())
}

/// Reads every message of an episode file from start to end.
///
/// A truncated or corrupt file is not an error: the episode holds every
/// complete step read before the damage, and `report.damage` says what
/// stopped the read. Errors are for files that hold no readable episode
/// header, or a format this build cannot read.
pub fn read_episode_with(path: impl AsRef<Path>, opts: &ReadOptions) -> Result<Episode> {
    let path = path.as_ref();
    let mut file = File::open(path).map_err(io_err(path))?;
    let file_bytes = file.metadata().map_err(io_err(path))?.len();
    // Reads are clamped to what is left of the file, so a bogus length below
    // the limit ends as "truncated" instead of allocating.
    let limit = opts.record_length_limit;
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_emit_chunks(true)
            .with_record_length_limit(limit),
    );
    let mut scan = Scan {
        schemas: BTreeMap::new(),
        channels: BTreeMap::new(),
        header: None,
        header_error: None,
        outcome: None,
        steps: BTreeMap::new(),
        current_step: 0,
        last_log_time: BTreeMap::new(),
        first_message_seen: false,
        report: ReadReport {
            file_bytes,
            ..Default::default()
        },
        path: path.to_path_buf(),
        limit,
        validate_crcs: opts.validate_crcs,
        check_views: opts.check_views,
        unzstd: None,
        chunk_buf: Vec::new(),
    };
    let mut pos: u64 = 0;
    while let Some(event) = reader.next_event() {
        match event {
            Err(e) => {
                scan.damage(describe_mcap_error(&e));
                break;
            }
            Ok(LinearReadEvent::ReadRequest(n)) => {
                let remaining =
                    usize::try_from(file_bytes.saturating_sub(pos)).unwrap_or(usize::MAX);
                // The reader asks for one record at a time, often a 9-byte
                // opcode and length; reading ahead takes a file in a few
                // dozen system calls instead of one or two a record.
                let n = n.max(READ_AHEAD).min(remaining).min(16 << 20);
                let got = if n == 0 {
                    0
                } else {
                    file.read(reader.insert(n)).map_err(io_err(path))?
                };
                pos += got as u64;
                reader.notify_read(got);
            }
            Ok(LinearReadEvent::Record { opcode, data }) => {
                match mcap::parse_record(opcode, data) {
                    Ok(rec) => scan.record(rec),
                    Err(e) => {
                        scan.damage(format!(
                            "malformed record (opcode {opcode:#04x}): {}",
                            describe_mcap_error(&e)
                        ));
                        break;
                    }
                }
            }
        }
    }
    if !scan.report.saw_footer && scan.report.damage.is_none() {
        scan.damage("file ends without a footer (truncated)".into());
    }
    if let Some(e) = scan.header_error.take() {
        return Err(e);
    }
    let Some(header) = scan.header.take() else {
        let message = match &scan.report.damage {
            Some(d) if scan.report.messages == 0 => {
                format!("no episode header could be read ({d})")
            }
            _ => format!("no message on {}", topics::EPISODE),
        };
        return Err(RecordError::NotAnEpisode {
            path: path.to_path_buf(),
            message,
        });
    };

    let mut steps = Vec::new();
    let mut expected = 0u32;
    let partials = std::mem::take(&mut scan.steps);
    for (index, partial) in partials {
        if index != expected {
            let gap = if index - expected == 1 {
                format!("step {expected} is")
            } else {
                format!("steps {expected}..{} are", index - 1)
            };
            scan.problem(
                "steps",
                format!(
                    "step {index} follows step {} ({gap} missing)",
                    expected as i64 - 1
                ),
            );
        }
        expected = index + 1;
        let missing = partial.missing();
        if !missing.is_empty() {
            // Reported once, as incomplete (not also as missing).
            scan.report.incomplete_steps.push((index, missing));
            continue;
        }
        if let Some(rec) = partial.into_record() {
            steps.push(rec);
        }
    }
    Ok(Episode {
        path: path.to_path_buf(),
        header,
        steps,
        outcome: scan.outcome.take(),
        report: scan.report,
    })
}

/// The episode overview, and where it came from.
#[derive(Debug, Clone)]
pub struct IndexRead {
    pub index: EpisodeIndex,
    /// True when read through the summary's metadata index (constant time);
    /// false when the file had to be read in full (no summary: truncated).
    pub from_summary: bool,
    pub file_bytes: u64,
    pub messages: u64,
    /// Damage found while falling back to a full read.
    pub damage: Option<String>,
    /// Why the file was read in full, when it was: `no summary` or
    /// `no cleartrace.index record`.
    pub full_read_reason: Option<&'static str>,
}

/// Reads the episode overview from the summary and the `cleartrace.index`
/// metadata record, without touching the messages; falls back to a full
/// read when the file has no summary.
pub fn read_index(path: impl AsRef<Path>) -> Result<IndexRead> {
    let path = path.as_ref();
    let fast = read_index_from_summary(path);
    let disagreements = match &fast {
        Ok(Some(read)) => summary_disagreements(path, Some(&read.index)),
        _ => summary_disagreements(path, None),
    };
    if let (Ok(Some(read)), true) = (&fast, disagreements.is_empty()) {
        return Ok(read.clone());
    }
    // No summary, or what the cheap reads found does not add up: read the
    // file in full for what it really holds, and say why.
    let reason = if has_summary(path) {
        "no cleartrace.index record"
    } else {
        "no summary"
    };
    let ep = match (read_episode(path), fast) {
        (Ok(ep), _) => ep,
        // The messages cannot be read either: show what the summary's
        // index says, marked damaged with every reason.
        (Err(e), Ok(Some(read))) => {
            let mut damage = disagreements;
            damage.push(format!("the messages cannot be read: {e}"));
            return Ok(IndexRead {
                damage: Some(damage.join("; ")),
                ..read
            });
        }
        (Err(e), _) => return Err(e),
    };
    let mut damage: Vec<String> = disagreements;
    if let Some(d) = &ep.report.damage {
        damage.push(d.clone());
    }
    Ok(IndexRead {
        index: ep.index(),
        from_summary: false,
        file_bytes: ep.report.file_bytes,
        messages: ep.report.messages,
        damage: (!damage.is_empty()).then(|| damage.join("; ")),
        full_read_reason: Some(reason),
    })
}

/// What the summary says that does not agree with itself, the footer, the
/// chunk headers or the episode index: checks of what [`read_index`] reads
/// anyway (plus one small read per chunk), not of every byte. Empty when
/// everything agrees, or when there is no footer (a truncated file, which
/// the full read reports). `validate` is the full check.
fn summary_disagreements(path: &Path, index: Option<&EpisodeIndex>) -> Vec<String> {
    let mut out = Vec::new();
    let Ok(mut file) = File::open(path) else {
        return vec!["cannot reopen the file".into()];
    };
    let file_bytes = file.metadata().map(|m| m.len()).unwrap_or(0);
    let Some(footer_at) = file_bytes.checked_sub(FOOTER_AND_MAGIC) else {
        return out;
    };
    let Some(footer) = read_footer(&mut file, file_bytes) else {
        return out;
    };
    let (summary_start, summary_crc) = (footer.summary_start, footer.summary_crc);
    let Some(head) = read_at(&mut file, file_bytes, 0, 8, 8) else {
        return vec!["no header magic".into()];
    };
    if head != b"\x89MCAP0\r\n" {
        out.push("the file does not start with the MCAP magic".into());
    }
    if summary_start == 0 || summary_start > footer_at {
        out.push(format!(
            "footer points at a summary at {summary_start}, outside the file"
        ));
        return out;
    }
    // The CRC covers the summary and the footer up to the CRC itself.
    let crc_end = file_bytes - 8 - 4;
    let Some(summary) = read_at(
        &mut file,
        file_bytes,
        summary_start,
        crc_end - summary_start,
        64 << 20,
    ) else {
        out.push("summary cannot be read (over 64 MiB or outside the file)".into());
        return out;
    };
    if summary_crc != 0 && crc32fast::hash(&summary) != summary_crc {
        out.push(format!(
            "summary CRC mismatch (footer says {summary_crc:08x}, computed {:08x})",
            crc32fast::hash(&summary)
        ));
        return out;
    }
    let mut stats = None;
    let mut chunks = Vec::new();
    for r in mcap::read::LinearReader::sans_magic(&summary[..(footer_at - summary_start) as usize])
    {
        match r {
            Ok(Record::Statistics(s)) => stats = Some(s),
            Ok(Record::ChunkIndex(c)) => chunks.push(c),
            Ok(_) => {}
            Err(e) => {
                out.push(format!(
                    "summary record unreadable: {}",
                    describe_mcap_error(&e)
                ));
                return out;
            }
        }
    }
    let Some(stats) = stats else {
        out.push("summary has no statistics record".into());
        return out;
    };
    if stats.chunk_count as usize != chunks.len() {
        out.push(format!(
            "statistics count {} chunks, the summary indexes {}",
            stats.chunk_count,
            chunks.len()
        ));
    }
    // One chunk per step is this recorder's layout, not a rule of the format:
    // files of other writers may hold every step in one chunk.
    let steps = index.map(|i| i.steps.len()).unwrap_or(0);
    if let Some(o) = index.and_then(|i| i.outcome.as_ref()) {
        if o.steps as usize != steps {
            out.push(format!(
                "the outcome counts {} steps, the index lists {steps}",
                o.steps
            ));
        }
    }
    if stats.message_count < steps as u64 {
        out.push(format!(
            "statistics count {} messages for {steps} steps",
            stats.message_count
        ));
    }
    for (i, c) in chunks.iter().enumerate() {
        let end = c.chunk_start_offset.checked_add(c.chunk_length);
        if end.is_none_or(|e| e > summary_start) || c.chunk_length < 9 {
            out.push(format!("chunk {i} is indexed outside the data section"));
            continue;
        }
        // opcode, length, start and end time, uncompressed size and CRC,
        // the compression name, the compressed size.
        let want = 1 + 8 + 8 + 8 + 8 + 4 + 4 + c.compression.len() as u64 + 8;
        let Some(h) = read_at(&mut file, file_bytes, c.chunk_start_offset, want, 1024) else {
            out.push(format!("chunk {i} header cannot be read"));
            continue;
        };
        let u64_at = |a: usize| u64::from_le_bytes(h[a..a + 8].try_into().unwrap_or_default());
        let name_at = 1 + 8 + 8 + 8 + 8 + 4 + 4;
        let agrees = h[0] == 0x06
            && u64_at(1) == c.chunk_length - 9
            && u64_at(9) == c.message_start_time
            && u64_at(17) == c.message_end_time
            && u64_at(25) == c.uncompressed_size
            && &h[name_at..name_at + c.compression.len()] == c.compression.as_bytes()
            && u64_at(name_at + c.compression.len()) == c.compressed_size;
        if !agrees {
            out.push(format!(
                "chunk {i} at offset {} does not match its index entry",
                c.chunk_start_offset
            ));
        }
    }
    out
}

/// Reads `len` bytes at `offset`, refusing ranges outside the file or over `max`.
fn read_at(file: &mut File, file_bytes: u64, offset: u64, len: u64, max: u64) -> Option<Vec<u8>> {
    let end = offset.checked_add(len)?;
    if end > file_bytes || len > max {
        return None;
    }
    let mut buf = vec![0u8; usize::try_from(len).ok()?];
    file.seek(SeekFrom::Start(offset)).ok()?;
    file.read_exact(&mut buf).ok()?;
    Some(buf)
}

/// The metadata indexes and the message count, read through the footer's
/// summary offsets: only the metadata-index and statistics groups are read,
/// so the time does not grow with the number of chunks.
fn summary_groups(
    file: &mut File,
    file_bytes: u64,
) -> Option<(Vec<mcap::records::MetadataIndex>, u64)> {
    let summary_offset_start = read_footer(file, file_bytes)?.summary_offset_start;
    if summary_offset_start == 0 {
        return None;
    }
    let footer_at = file_bytes - FOOTER_AND_MAGIC;
    let offsets = read_at(
        file,
        file_bytes,
        summary_offset_start,
        footer_at.checked_sub(summary_offset_start)?,
        1 << 20,
    )?;
    let mut indexes = Vec::new();
    let mut messages = 0;
    for rec in mcap::read::LinearReader::sans_magic(&offsets) {
        let Ok(Record::SummaryOffset(o)) = rec else {
            return None;
        };
        if o.group_opcode != 0x0d && o.group_opcode != 0x0b {
            continue;
        }
        let group = read_at(file, file_bytes, o.group_start, o.group_length, 16 << 20)?;
        for r in mcap::read::LinearReader::sans_magic(&group) {
            match r.ok()? {
                Record::MetadataIndex(m) => indexes.push(m),
                Record::Statistics(st) => messages = st.message_count,
                _ => {}
            }
        }
    }
    Some((indexes, messages))
}

/// The footer record (opcode, length, summary_start, summary_offset_start,
/// crc) and the closing magic, in bytes.
const FOOTER_AND_MAGIC: u64 = 1 + 8 + 8 + 8 + 4 + 8;

/// Whether the footer points at a summary section.
fn has_summary(path: &Path) -> bool {
    let Ok(mut file) = File::open(path) else {
        return false;
    };
    let file_bytes = file.metadata().map(|m| m.len()).unwrap_or(0);
    read_footer(&mut file, file_bytes).is_some_and(|f| f.summary_start != 0)
}

/// The footer record at the end of the file, parsed by mcap; `None` when
/// the file does not end with a footer and the closing magic (a truncated
/// or foreign file).
fn read_footer(file: &mut File, file_bytes: u64) -> Option<mcap::records::Footer> {
    let at = file_bytes.checked_sub(FOOTER_AND_MAGIC)?;
    let tail = read_at(file, file_bytes, at, FOOTER_AND_MAGIC, 64)?;
    let (record, magic) = tail.split_at(tail.len() - mcap::MAGIC.len());
    if record[0] != 0x02 || magic != mcap::MAGIC {
        return None;
    }
    match mcap::parse_record(0x02, &record[9..]) {
        Ok(Record::Footer(f)) => Some(f),
        _ => None,
    }
}

fn read_index_from_summary(path: &Path) -> Result<Option<IndexRead>> {
    let mut file = File::open(path).map_err(io_err(path))?;
    let file_bytes = file.metadata().map_err(io_err(path))?.len();
    let bad = |m: String| RecordError::Mcap {
        path: path.to_path_buf(),
        message: m,
    };
    let (metadata_indexes, messages) = match summary_groups(&mut file, file_bytes) {
        Some(x) => x,
        None => {
            // No summary offsets: read the whole summary section.
            let mut reader = SummaryReader::new_with_options(
                SummaryReaderOptions::default()
                    .with_file_size(file_bytes)
                    .with_record_length_limit(64 << 20),
            );
            while let Some(event) = reader.next_event() {
                match event.map_err(|e| bad(describe_mcap_error(&e)))? {
                    SummaryReadEvent::ReadRequest(n) => {
                        let got = file.read(reader.insert(n)).map_err(io_err(path))?;
                        reader.notify_read(got);
                    }
                    SummaryReadEvent::SeekRequest(to) => {
                        let at = file.seek(to).map_err(io_err(path))?;
                        reader.notify_seeked(at);
                    }
                }
            }
            let Some(summary) = reader.finish() else {
                return Ok(None);
            };
            (
                summary.metadata_indexes.clone(),
                summary.stats.map(|s| s.message_count).unwrap_or(0),
            )
        }
    };
    let Some(idx) = metadata_indexes
        .iter()
        .find(|m| m.name == topics::INDEX_METADATA)
    else {
        return Ok(None);
    };
    let end = idx
        .offset
        .checked_add(idx.length)
        .filter(|&e| e <= file_bytes && idx.length <= 64 << 20);
    if end.is_none() {
        return Err(bad("metadata index points outside the file".into()));
    }
    let mut buf = vec![0u8; idx.length as usize];
    file.seek(SeekFrom::Start(idx.offset))
        .map_err(io_err(path))?;
    file.read_exact(&mut buf).map_err(io_err(path))?;
    let mut records = mcap::read::LinearReader::sans_magic(&buf);
    let metadata = match records.next() {
        Some(Ok(Record::Metadata(m))) => m,
        _ => {
            return Err(bad(
                "metadata index does not point at a metadata record".into()
            ))
        }
    };
    let json = metadata
        .metadata
        .get("index")
        .ok_or_else(|| bad("cleartrace.index has no `index` entry".into()))?;
    let index: EpisodeIndex = serde_json::from_str(json)
        .map_err(|e| bad(format!("cleartrace.index is not valid: {e}")))?;
    index
        .header
        .format_version
        .check_readable()
        .map_err(|e| RecordError::Version {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    Ok(Some(IndexRead {
        index,
        from_summary: true,
        full_read_reason: None,
        file_bytes,
        messages,
        damage: None,
    }))
}
