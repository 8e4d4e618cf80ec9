use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use cleartrace_schemas::foxglove::Time;
use cleartrace_schemas::{
    schema, topics, trajectory_pb, AbsentPart, EpisodeHeader, EpisodeIndex, EpisodeOutcome,
    StepRecord, StepSummary, Trajectory, FORMAT_VERSION,
};
use mcap::records::{MessageHeader, Metadata};
use mcap::write::NoSeek;
use mcap::{Attachment, WriteOptions};
use serde::Serialize;

use crate::durable::{parent_dir, sync_dir, Durability};
use crate::error::{io_err, mcap_err, RecordError, Result};
use crate::foxglove_view;

/// How to write episode files. `RecordOptions::default().create(path, &header)`.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    zstd_level: u32,
    chunk_size: u64,
    durability: Durability,
}

impl Default for RecordOptions {
    fn default() -> Self {
        // Chunks close at the end of every step anyway; the size only bounds
        // how large one step's chunk may grow before it is split.
        RecordOptions {
            zstd_level: 3,
            chunk_size: 4 * 1024 * 1024,
            durability: Durability::default(),
        }
    }
}

impl RecordOptions {
    /// zstd level for chunks (1 fastest .. 19 smallest). Default 3.
    pub fn zstd_level(mut self, level: u32) -> Self {
        self.zstd_level = level.clamp(1, 19);
        self
    }

    /// Largest uncompressed chunk before it is closed mid-step. Default 4 MiB.
    pub fn chunk_size(mut self, bytes: u64) -> Self {
        self.chunk_size = bytes.max(1024);
        self
    }

    /// When data is synced to the disk. Default [`Durability::Episode`]: the
    /// file is synced when it is finished; with [`Durability::Step`] each
    /// step's chunk is synced before [`Recorder::write_step`] returns.
    pub fn durability(mut self, durability: Durability) -> Self {
        self.durability = durability;
        self
    }

    /// Creates `path` (replacing it) and writes the episode header and scene.
    pub fn create(self, path: impl AsRef<Path>, header: &EpisodeHeader) -> Result<Recorder> {
        let path = path.as_ref().to_path_buf();
        check_version(&path, header)?;
        let v = header.format_version;
        let file = File::create(&path).map_err(io_err(&path))?;
        let sync_file = match self.durability {
            Durability::None => None,
            _ => Some(file.try_clone().map_err(io_err(&path))?),
        };
        let mut writer = WriteOptions::new()
            .profile(topics::PROFILE)
            .library(format!("cleartrace {}", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(self.zstd_level)
            .compression_threads(0)
            .chunk_size(Some(self.chunk_size))
            // A chunk (one step) is compressed in memory and written once:
            // a writer that seeks back to each chunk's header costs a
            // flush and a system call for every record's position.
            .disable_seeking(true)
            .create(NoSeek::new(BufWriter::with_capacity(1 << 20, file)))
            .map_err(|e| mcap_err(&path, e))?;
        let mut channels = BTreeMap::new();
        // Format 1.2 writes the trajectory as protobuf columns; an older
        // minor keeps its JSON trajectory.
        let binary_trajectory = v >= trajectory_pb::SINCE;
        for (topic, schema_name) in topics::TOPIC_SCHEMAS {
            let (schema_encoding, schema_data, encoding) =
                if topic == topics::TRAJECTORY && binary_trajectory {
                    let set = trajectory_pb::descriptor_set();
                    (trajectory_pb::ENCODING, set, trajectory_pb::ENCODING)
                } else {
                    let text = schema_texts()
                        .get(schema_name)
                        .map(String::as_str)
                        .unwrap_or("{}");
                    ("jsonschema", text.as_bytes().to_vec(), "json")
                };
            let sid = writer
                .add_schema(schema_name, schema_encoding, &schema_data)
                .map_err(|e| mcap_err(&path, e))?;
            let cid = writer
                .add_channel(sid, topic, encoding, &BTreeMap::new())
                .map_err(|e| mcap_err(&path, e))?;
            channels.insert(topic, cid);
        }
        let mut rec = Recorder {
            path,
            writer: Some(writer),
            sync_file,
            durability: self.durability,
            failed: false,
            channels,
            binary_trajectory,
            header: header.clone(),
            next_step: 0,
            last_t_end_ns: 0,
            steps: Vec::new(),
            scratch: Vec::with_capacity(1 << 16),
        };
        let scene =
            serde_json::to_vec_pretty(&header.scene).map_err(|e| rec.invalid(e.to_string()))?;
        rec.mcap(|w| {
            w.attach(&Attachment {
                log_time: header.created_unix_ns,
                create_time: header.created_unix_ns,
                name: topics::SCENE_ATTACHMENT.into(),
                media_type: "application/json".into(),
                data: scene.into(),
            })
        })?;
        rec.publish(topics::EPISODE, 0, header.created_unix_ns, header)?;
        rec.mcap(|w| w.flush())?;
        if rec.durability == Durability::Step {
            rec.sync_data()?;
            sync_dir(parent_dir(&rec.path))?;
        }
        Ok(rec)
    }
}

pub(crate) fn schema_texts() -> &'static BTreeMap<&'static str, String> {
    static TEXTS: OnceLock<BTreeMap<&'static str, String>> = OnceLock::new();
    // Compact: the summary repeats every schema uncompressed.
    TEXTS.get_or_init(|| {
        schema::all()
            .into_iter()
            .map(|(n, s)| (n, serde_json::to_string(&s).unwrap_or_default()))
            .collect()
    })
}

/// Refuses a header this build cannot write. An older minor of the same
/// major is written as it is (a recovered or ingested 1.0 episode): every
/// later addition is optional.
pub(crate) fn check_version(path: &Path, header: &EpisodeHeader) -> Result<()> {
    let v = header.format_version;
    if v.major != FORMAT_VERSION.major || v.minor > FORMAT_VERSION.minor {
        return Err(RecordError::Version {
            path: path.to_path_buf(),
            message: format!(
                "this build writes format {}.0 to {FORMAT_VERSION}, header says {v}",
                FORMAT_VERSION.major
            ),
        });
    }
    Ok(())
}

/// What a step must keep to be written after the steps before it: its
/// number, its parts' consistency, its times. Checked before anything of
/// the step is written.
#[derive(Debug, Clone)]
pub(crate) struct StepRules {
    path: PathBuf,
    next_step: u32,
    last_t_end_ns: u64,
    joints: usize,
}

impl StepRules {
    /// The rules of the first step of an episode with `header`.
    pub(crate) fn first(path: &Path, header: &EpisodeHeader) -> StepRules {
        StepRules {
            path: path.to_path_buf(),
            next_step: 0,
            last_t_end_ns: 0,
            joints: header.robot.joint_names.len(),
        }
    }

    /// Checks `step`; on success the rules move on to the step after it.
    pub(crate) fn check(&mut self, step: &StepRecord) -> Result<()> {
        let index = step.step();
        let refuse = |message: String| RecordError::InvalidStep {
            path: self.path.clone(),
            step: index,
            message,
        };
        if index != self.next_step {
            return Err(refuse(format!(
                "expected step {} next (steps are numbered from 0 without gaps)",
                self.next_step
            )));
        }
        let problems = step.problems(self.joints);
        if !problems.is_empty() {
            return Err(refuse(problems.join("; ")));
        }
        if step.observation.t_ns < self.last_t_end_ns {
            return Err(refuse(format!(
                "starts at {} ns, before the previous step ended ({} ns)",
                step.observation.t_ns, self.last_t_end_ns
            )));
        }
        self.next_step += 1;
        self.last_t_end_ns = step.outcome.t_end_ns;
        Ok(())
    }
}

/// What [`Recorder::finish`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordSummary {
    pub path: PathBuf,
    pub steps: u32,
    pub messages: u64,
    pub chunks: u32,
    pub bytes: u64,
}

/// The file as the MCAP writer sees it: buffered, its position counted.
type Sink = NoSeek<BufWriter<File>>;

/// Writes one episode, step by step. Call [`Recorder::finish`]; a recorder
/// that is dropped unfinished closes the file (every step written so far
/// stays readable, there is no outcome) and says so on stderr.
pub struct Recorder {
    path: PathBuf,
    writer: Option<mcap::Writer<Sink>>,
    /// The same file, for `fsync` (the MCAP writer owns the buffered one).
    sync_file: Option<File>,
    durability: Durability,
    /// A write failed and its error was returned: the file cannot be closed.
    failed: bool,
    channels: BTreeMap<&'static str, u16>,
    /// The trajectory channel is protobuf (format 1.2 and later).
    binary_trajectory: bool,
    header: EpisodeHeader,
    next_step: u32,
    last_t_end_ns: u64,
    steps: Vec<StepSummary>,
    scratch: Vec<u8>,
}

impl Recorder {
    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn header(&self) -> &EpisodeHeader {
        &self.header
    }

    /// Steps written so far.
    pub fn steps_written(&self) -> u32 {
        self.next_step
    }

    /// The rules the next step must keep.
    pub(crate) fn rules(&self) -> StepRules {
        StepRules {
            path: self.path.clone(),
            next_step: self.next_step,
            last_t_end_ns: self.last_t_end_ns,
            joints: self.header.robot.joint_names.len(),
        }
    }

    fn sync_data(&mut self) -> Result<()> {
        let r = match &self.sync_file {
            Some(f) => f.sync_data().map_err(io_err(&self.path)),
            None => Ok(()),
        };
        self.failed |= r.is_err();
        r
    }

    fn invalid(&self, message: String) -> RecordError {
        RecordError::Invalid {
            path: self.path.clone(),
            message,
        }
    }

    fn mcap<T>(
        &mut self,
        f: impl FnOnce(&mut mcap::Writer<Sink>) -> mcap::McapResult<T>,
    ) -> Result<T> {
        let path = &self.path;
        let w = self.writer.as_mut().ok_or_else(|| RecordError::Invalid {
            path: path.clone(),
            message: "recorder already finished".into(),
        })?;
        let r = f(w).map_err(|e| mcap_err(path, e));
        self.failed |= r.is_err();
        r
    }

    fn publish<T: Serialize>(
        &mut self,
        topic: &'static str,
        sequence: u32,
        log_ns: u64,
        msg: &T,
    ) -> Result<()> {
        let mut buf = std::mem::take(&mut self.scratch);
        buf.clear();
        let res = match serde_json::to_writer(&mut buf, msg) {
            Ok(()) => self.publish_bytes(topic, sequence, log_ns, &buf),
            Err(e) => Err(self.invalid(format!("cannot encode {topic}: {e}"))),
        };
        self.scratch = buf;
        res
    }

    fn publish_bytes(
        &mut self,
        topic: &'static str,
        sequence: u32,
        log_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        let header = MessageHeader {
            channel_id: self.channels[topic],
            sequence,
            log_time: log_ns,
            publish_time: log_ns,
        };
        self.mcap(|w| w.write_to_known_channel(&header, data))
    }

    fn publish_trajectory(&mut self, sequence: u32, log_ns: u64, t: &Trajectory) -> Result<()> {
        if !self.binary_trajectory {
            return self.publish(topics::TRAJECTORY, sequence, log_ns, t);
        }
        let mut buf = std::mem::take(&mut self.scratch);
        trajectory_pb::encode(t, &mut buf);
        let res = self.publish_bytes(topics::TRAJECTORY, sequence, log_ns, &buf);
        self.scratch = buf;
        res
    }

    /// Writes one complete planning step and closes the chunk, so that a
    /// crash afterwards loses nothing of it. Steps must come in order from 0,
    /// with consistent parts; a step that breaks the rules is refused before
    /// anything of it is written.
    pub fn write_step(&mut self, step: &StepRecord) -> Result<()> {
        self.rules().check(step)?;
        let index = step.step();
        let base = self.header.created_unix_ns;
        let t0 = base.saturating_add(step.observation.t_ns);
        let t1 = base.saturating_add(step.outcome.t_end_ns);
        let time0 = Time::from_ns(t0);
        let cam = step.observation.camera.frame_id.clone();

        self.publish(topics::OBSERVATION, index, t0, &step.observation)?;
        if !step.observation.is_absent(AbsentPart::Image) {
            let rgb =
                foxglove_view::compressed_image(time0, &cam, step.image.format, &step.image.data);
            self.publish(topics::CAMERA_RGB, index, t0, &rgb)?;
        }
        if let Some(d) = &step.depth {
            let depth = foxglove_view::raw_depth(time0, &cam, d.width, d.height, &d.data);
            self.publish(topics::CAMERA_DEPTH, index, t0, &depth)?;
        }
        self.publish(
            topics::TF,
            index,
            t0,
            &foxglove_view::step_transforms(time0, step),
        )?;
        self.publish(
            topics::SCENE,
            index,
            t0,
            &foxglove_view::scene_update(time0, step),
        )?;
        self.publish(topics::PROMPT, index, t0, &step.prompt)?;
        self.publish(topics::VLM, index, t0, &step.vlm)?;
        self.publish(topics::ACTION, index, t0, &step.action)?;
        self.publish(
            topics::LOG,
            index,
            t0,
            &foxglove_view::decision_log(time0, step),
        )?;
        for (log_ns, tf) in foxglove_view::trajectory_transforms(step, base) {
            self.publish(topics::TF, index, log_ns, &tf)?;
        }
        self.publish_trajectory(index, t1, &step.trajectory)?;
        self.publish(topics::OUTCOME, index, t1, &step.outcome)?;
        self.mcap(|w| w.flush())?;
        if self.durability == Durability::Step {
            self.sync_data()?;
        }

        self.steps.push(StepSummary {
            step: index,
            action: step.action.display(),
            success: step.outcome.feedback.success,
            error: step.outcome.feedback.error,
            t_end_ns: step.outcome.t_end_ns,
        });
        self.next_step += 1;
        self.last_t_end_ns = step.outcome.t_end_ns;
        Ok(())
    }

    /// Writes the episode outcome, the index and the summary, and closes the file.
    ///
    /// If `outcome.steps` disagrees with the steps written, the file is still
    /// closed (with every step, without the outcome) and the error says what is missing.
    pub fn finish(mut self, outcome: &EpisodeOutcome) -> Result<RecordSummary> {
        if outcome.steps != self.next_step {
            let message = if outcome.steps > self.next_step {
                format!(
                    "outcome counts {} steps but only {} were recorded (steps {}..{} are missing)",
                    outcome.steps,
                    self.next_step,
                    self.next_step,
                    outcome.steps - 1
                )
            } else {
                format!(
                    "outcome counts {} steps but {} were recorded",
                    outcome.steps, self.next_step
                )
            };
            self.close(None)?;
            return Err(RecordError::Integrity {
                path: self.path.clone(),
                message,
            });
        }
        let bad = [
            outcome.final_target_lift_m,
            outcome.max_target_lift_m,
            outcome.hold_time_s,
            outcome.episode_time_s,
            outcome.wall_time_s,
        ]
        .iter()
        .any(|v| !v.is_finite());
        if bad {
            self.close(None)?;
            return Err(self
                .invalid("episode outcome holds a non-finite number; it was not written".into()));
        }
        // Unknown success is said by the header, up front; a success
        // nobody could tell is not a failure, nor the other way round.
        let unknown = self
            .header
            .absent
            .contains(&cleartrace_schemas::AbsentPart::EpisodeSuccess);
        if outcome.success.is_none() != unknown {
            self.close(None)?;
            return Err(self.invalid(if unknown {
                "the header says nobody can tell the episode's success (episode_success absent), \
                 but the outcome gives one; it was not written"
                    .into()
            } else {
                "the outcome's success is null (unknown), but the header does not list \
                 episode_success as absent; it was not written"
                    .into()
            }));
        }
        self.close(Some(outcome))
    }

    /// Closes the file without an outcome (every step stays readable), for an
    /// episode that cannot be finished. `validate` reports it as incomplete.
    pub fn abandon(mut self) -> Result<RecordSummary> {
        self.close(None)
    }

    fn close(&mut self, outcome: Option<&EpisodeOutcome>) -> Result<RecordSummary> {
        let end_ns = self
            .header
            .created_unix_ns
            .saturating_add(self.last_t_end_ns);
        if let Some(o) = outcome {
            self.publish(topics::EPISODE_OUTCOME, self.next_step, end_ns, o)?;
            self.publish(
                topics::LOG,
                self.next_step,
                end_ns,
                &foxglove_view::outcome_log(Time::from_ns(end_ns), o),
            )?;
        }
        let index = EpisodeIndex {
            header: self.header.clone(),
            steps: std::mem::take(&mut self.steps),
            outcome: outcome.cloned(),
        };
        let index_json = serde_json::to_string(&index).map_err(|e| self.invalid(e.to_string()))?;
        let metadata = Metadata {
            name: topics::INDEX_METADATA.into(),
            metadata: BTreeMap::from([
                (
                    "format_version".to_string(),
                    self.header.format_version.to_string(),
                ),
                ("episode_id".to_string(), self.header.episode_id.clone()),
                ("index".to_string(), index_json),
            ]),
        };
        self.mcap(|w| w.write_metadata(&metadata))?;
        let summary = self.mcap(|w| w.finish())?;
        let writer = self.writer.take().map(|w| w.into_inner());
        if let Some(mut bw) = writer {
            use std::io::Write;
            bw.flush().map_err(io_err(&self.path))?;
        }
        if let Some(f) = self.sync_file.take() {
            f.sync_all().map_err(io_err(&self.path))?;
            sync_dir(parent_dir(&self.path))?;
        }
        let stats = summary.stats.unwrap_or_default();
        let bytes = std::fs::metadata(&self.path)
            .map_err(io_err(&self.path))?
            .len();
        Ok(RecordSummary {
            path: self.path.clone(),
            steps: self.next_step,
            messages: stats.message_count,
            chunks: stats.chunk_count,
            bytes,
        })
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if self.failed {
            // The error that stopped the recording was returned already;
            // closing would only fail again.
            return;
        }
        if self.writer.is_some() {
            let steps = self.next_step;
            match self.close(None) {
                Ok(_) => eprintln!(
                    "warning: {}: recorder dropped without finish(): file closed with {steps} steps and no episode outcome",
                    self.path.display()
                ),
                Err(e) => eprintln!("error: {}: recorder dropped without finish() and closing failed: {e}", self.path.display()),
            }
        }
    }
}
