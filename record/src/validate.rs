use std::fs::File;
use std::io::{Read, Seek};
use std::path::{Path, PathBuf};

use cleartrace_schemas::fields::{differences, Difference, Rule, Tree};
use cleartrace_schemas::{
    topics, trajectory_pb, EpisodeIndex, EpisodeOutcome, SceneConfig, Source, Termination,
};
use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};

use crate::read::{read_episode_with, ReadOptions};

/// Every problem found in one file; empty means valid. Each problem starts
/// with the rule it breaks in brackets (`[index] step 3: ...`), the rules of
/// `docs/FORMAT.md` ("Validity"). Warnings do not make a file invalid.
#[derive(Debug, Clone)]
pub struct ValidationReport {
    pub path: PathBuf,
    pub steps: u32,
    pub problems: Vec<String>,
    pub warnings: Vec<String>,
    /// The episode header, when the file has a readable one.
    pub header: Option<cleartrace_schemas::EpisodeHeader>,
}

impl ValidationReport {
    pub fn is_valid(&self) -> bool {
        self.problems.is_empty()
    }
}

/// Checks one episode file: the MCAP structure (CRCs, footer, summary,
/// statistics and chunk indexes against the data), every channel's schema
/// and encoding, every message decoded against its schema type, and the
/// integrity rules (steps from 0 without gaps, every step complete and
/// self-consistent, one outcome that counts the steps and agrees with the
/// last step, the index and the scene attachment matching the episode field
/// by field).
pub fn validate_file(path: impl AsRef<Path>) -> ValidationReport {
    let path = path.as_ref();
    let mut problems = Vec::new();
    let opts = ReadOptions {
        check_views: true,
        ..ReadOptions::default()
    };
    let ep = match read_episode_with(path, &opts) {
        Ok(ep) => ep,
        Err(e) => {
            return ValidationReport {
                path: path.to_path_buf(),
                steps: 0,
                problems: vec![format!("[mcap] {e}")],
                warnings: Vec::new(),
                header: None,
            };
        }
    };
    let r = &ep.report;
    if let Some(d) = &r.damage {
        problems.push(format!(
            "[mcap] damaged: {d}; `cleartrace recover` can salvage the complete steps"
        ));
    }
    problems.extend(r.problems.iter().cloned());
    for (topic, (schema, schema_enc, message_enc)) in &r.channels {
        // JSON messages have a JSON Schema; the protobuf trajectory of
        // format 1.2 has its descriptor set.
        let expected = match message_enc.as_str() {
            trajectory_pb::ENCODING if topic == topics::TRAJECTORY => trajectory_pb::ENCODING,
            _ => "jsonschema",
        };
        if topics::schema_for_topic(topic).is_some() && schema_enc != expected {
            problems.push(format!(
                "[schema] {topic}: schema {schema} has encoding {schema_enc:?}, expected {expected:?}"
            ));
        }
    }
    for (step, missing) in &r.incomplete_steps {
        problems.push(format!(
            "[steps] step {step} is incomplete: no {}",
            missing.join(", ")
        ));
    }
    let joints = ep.header.robot.joint_names.len();
    if joints != cleartrace_schemas::NUM_JOINTS {
        problems.push(format!(
            "[header] robot has {joints} joint names, expected {}",
            cleartrace_schemas::NUM_JOINTS
        ));
    }
    let header_absent = &ep.header.absent;
    if header_absent.windows(2).any(|w| w[0] >= w[1]) {
        problems.push("[absent] header.absent is not sorted without repeats".into());
    }
    for s in &ep.steps {
        for p in s.problems(joints) {
            let rule = if p.contains("absent") {
                "absent"
            } else if p.starts_with("action") {
                "action"
            } else {
                "step"
            };
            problems.push(format!("[{rule}] step {}: {p}", s.step()));
        }
        // What the header says no step has, no step may have.
        for part in header_absent.iter().filter(|p| {
            !matches!(
                **p,
                cleartrace_schemas::AbsentPart::Scene
                    | cleartrace_schemas::AbsentPart::EpisodeSuccess
            )
        }) {
            if !s.observation.is_absent(*part) {
                problems.push(format!(
                    "[absent] step {}: the header lists {} as absent but the step does not",
                    s.step(),
                    part.as_str()
                ));
            }
        }
    }
    for w in ep.steps.windows(2) {
        if w[1].observation.t_ns < w[0].outcome.t_end_ns {
            problems.push(format!(
                "[times] step {} starts before step {} ended",
                w[1].step(),
                w[0].step()
            ));
        }
    }
    match &ep.outcome {
        None => {
            problems.push("[outcome] no episode outcome (the recording was not finished)".into())
        }
        Some(o) if o.steps as usize != ep.steps.len() => problems.push(format!(
            "[outcome] episode outcome counts {} steps, the file holds {} complete steps",
            o.steps,
            ep.steps.len()
        )),
        Some(o) => check_outcome(&ep, o, &mut problems),
    }
    match r
        .attachments
        .iter()
        .find(|(n, _)| n == topics::SCENE_ATTACHMENT)
    {
        None => problems.push(format!(
            "[scene] no {} attachment",
            topics::SCENE_ATTACHMENT
        )),
        Some((_, bytes)) => match serde_json::from_slice::<SceneConfig>(bytes) {
            Ok(scene) => {
                for d in field_differences("scene", &scene, &ep.header.scene) {
                    problems.push(format!(
                        "[scene] {} differs from the header's scene at {}: attachment {}, header {}",
                        topics::SCENE_ATTACHMENT,
                        d.path,
                        d.left.show(80),
                        d.right.show(80)
                    ));
                }
            }
            Err(e) => problems.push(format!(
                "[scene] {} is not a scene: {e}",
                topics::SCENE_ATTACHMENT
            )),
        },
    }
    match r.metadata.iter().find(|(n, _)| n == topics::INDEX_METADATA) {
        None => problems.push(format!(
            "[index] no {} metadata record",
            topics::INDEX_METADATA
        )),
        Some((_, m)) => match m
            .get("index")
            .map(|j| serde_json::from_str::<EpisodeIndex>(j))
        {
            Some(Ok(index)) => check_index(&index, &ep.index(), &mut problems),
            Some(Err(e)) => problems.push(format!(
                "[index] {} is not valid: {e}",
                topics::INDEX_METADATA
            )),
            None => problems.push(format!(
                "[index] {} has no `index` entry",
                topics::INDEX_METADATA
            )),
        },
    }
    if r.damage.is_none() {
        let mut summary = Vec::new();
        check_summary(path, r, &mut summary);
        problems.extend(summary.into_iter().map(|p| format!("[mcap] {p}")));
    }
    ValidationReport {
        path: path.to_path_buf(),
        steps: ep.steps.len() as u32,
        problems,
        warnings: unknown_field_warnings(&ep),
        header: Some(ep.header.clone()),
    }
}

/// Fields no schema of this build defines, unless the file is of a newer
/// minor version (whose new fields are expected).
fn unknown_field_warnings(ep: &crate::Episode) -> Vec<String> {
    let newer = ep.header.format_version.minor > cleartrace_schemas::FORMAT_VERSION.minor;
    if newer {
        return Vec::new();
    }
    let mut out: Vec<String> = ep
        .report
        .unknown_fields
        .iter()
        .map(|f| {
            let declared = ep.header.format_version;
            if declared == cleartrace_schemas::FORMAT_VERSION {
                format!("[fields] {f} is not a field of format {declared}; readers ignore it")
            } else {
                // The file declares an older version: its fields are a
                // subset of this build's, so the field is in neither.
                format!(
                    "[fields] {f} is not a field of format {declared}, which the file declares (nor of any later version up to {}); readers ignore it",
                    cleartrace_schemas::FORMAT_VERSION
                )
            }
        })
        .collect();
    if ep.report.unknown_fields.len() >= crate::read::MAX_UNKNOWN_FIELDS {
        out.push("[fields] ... further unknown fields not listed".into());
    }
    out
}

/// At most this many differing fields are listed per comparison.
const MAX_FIELDS: usize = 10;

/// Every field (exactly compared) at which `a` and `b` differ, up to [`MAX_FIELDS`].
fn field_differences<T: serde::Serialize>(root: &str, a: &T, b: &T) -> Vec<Difference> {
    match (Tree::of(a), Tree::of(b)) {
        (Ok(x), Ok(y)) => differences(root, &x, &y, &|_: &str| Rule::Exact, MAX_FIELDS),
        _ => Vec::new(),
    }
}

/// The index against the episode's own messages, field by field.
fn check_index(index: &EpisodeIndex, messages: &EpisodeIndex, problems: &mut Vec<String>) {
    let name = topics::INDEX_METADATA;
    for d in field_differences("index", index, messages) {
        let (a, b) = (d.left.show(80), d.right.show(80));
        let field = d.path.strip_prefix("index.").unwrap_or(&d.path);
        let step = field
            .strip_prefix("steps[")
            .and_then(|r| r.split(']').next())
            .filter(|_| !d.length_mismatch);
        let what = if d.length_mismatch && field == "steps" {
            format!("{name} lists {a} steps, the file holds {b}")
        } else if let Some(k) = step {
            format!("step {k}: {name} has {field} = {a}, the step's messages say {b}")
        } else if field.starts_with("header") {
            format!("{name} has {field} = {a}, the episode header says {b}")
        } else if field.starts_with("outcome") {
            format!("{name} has {field} = {a}, the episode outcome says {b}")
        } else {
            format!("{name} has {field} = {a}, the messages say {b}")
        };
        problems.push(format!("[index] {what}"));
    }
}

/// The episode outcome against the steps: what can be checked without physics.
fn check_outcome(ep: &crate::Episode, o: &EpisodeOutcome, problems: &mut Vec<String>) {
    let mut bad = |p: String| problems.push(format!("[outcome] episode outcome: {p}"));
    let success_text = match o.success {
        Some(s) => s.to_string(),
        None => "null (unknown)".to_string(),
    };
    let unknown = ep
        .header
        .absent
        .contains(&cleartrace_schemas::AbsentPart::EpisodeSuccess);
    match o.success {
        Some(s) if s != (o.termination == Termination::Success) => bad(format!(
            "success is {success_text} but termination is {:?}",
            termination_name(o.termination)
        )),
        None if o.termination == Termination::Success => {
            bad("success is null (unknown) but termination is \"success\"".into())
        }
        _ => {}
    }
    if o.success.is_none() && !unknown {
        bad("success is null (unknown) but the header does not mark episode_success absent".into());
    }
    if o.success.is_some() && unknown {
        bad(format!(
            "success is {success_text} but the header marks episode_success absent"
        ));
    }
    if o.succeeded() && o.root_cause.is_some() {
        bad("success is true but a root_cause is given".into());
    }
    let failed = ep
        .steps
        .iter()
        .filter(|s| !s.outcome.feedback.success)
        .count();
    if o.replans as usize > failed {
        bad(format!(
            "replans is {} but only {failed} steps failed",
            o.replans
        ));
    }
    let Some(last) = ep.steps.last() else {
        return;
    };
    let k = last.step();
    let lo = &last.outcome;
    let t_end_s = lo.t_end_ns as f64 * 1e-9;
    if (o.episode_time_s - t_end_s).abs() > 1e-9 {
        bad(format!(
            "episode_time_s is {} but the last step (step {k}) ends at outcome.t_end_ns = {} ns",
            o.episode_time_s, lo.t_end_ns
        ));
    }
    // The last lift measured: a step that marks `target_lift` absent (a
    // boundary recording's `observe` or `reset`) has only a placeholder.
    let measured = ep.steps.iter().rev().find(|s| {
        !s.observation
            .is_absent(cleartrace_schemas::AbsentPart::TargetLift)
    });
    if let Some(m) = measured {
        if (o.final_target_lift_m - m.outcome.target_lift_m).abs() > 1e-9 {
            let which = if m.step() == k {
                format!("the last step (step {k})")
            } else {
                format!("the last step that measured it (step {})", m.step())
            };
            bad(format!(
                "final_target_lift_m is {} but {which} has outcome.target_lift_m = {}",
                o.final_target_lift_m, m.outcome.target_lift_m
            ));
        }
    }
    if let Some(s) = ep
        .steps
        .iter()
        .find(|s| s.outcome.target_lift_m > o.max_target_lift_m + 1e-9)
    {
        bad(format!(
            "max_target_lift_m is {} but step {} has outcome.target_lift_m = {}",
            o.max_target_lift_m,
            s.step(),
            s.outcome.target_lift_m
        ));
    }
    let target = &ep.header.scene.target.name;
    match o.termination {
        // At a boundary the success is the user's rule (`proxy mcp
        // --success-tool`), which need not be about the last call.
        Termination::Success if !lo.feedback.success && ep.header.source != Source::External => bad(format!(
            "termination is success but the last step (step {k}) has outcome.feedback.success = false"
        )),
        Termination::TargetKnockedOut if !lo.knocked_out.contains(target) => bad(format!(
            "termination is target_knocked_out but the last step (step {k}) has outcome.knocked_out = {:?}, without the target {target:?}",
            lo.knocked_out
        )),
        Termination::ObstacleKnockedOut if !lo.knocked_out.iter().any(|n| n != target) => {
            bad(format!(
                "termination is obstacle_knocked_out but the last step (step {k}) has outcome.knocked_out = {:?}, no obstacle",
                lo.knocked_out
            ))
        }
        _ => {}
    }
}

fn termination_name(t: Termination) -> String {
    serde_json::to_value(t)
        .ok()
        .and_then(|v| v.as_str().map(String::from))
        .unwrap_or_default()
}

fn check_summary(path: &Path, r: &crate::ReadReport, problems: &mut Vec<String>) {
    let summary = (|| -> Result<Option<mcap::Summary>, String> {
        let mut f = File::open(path).map_err(|e| e.to_string())?;
        let mut reader = SummaryReader::new_with_options(
            SummaryReaderOptions::default()
                .with_file_size(r.file_bytes)
                .with_record_length_limit(64 << 20),
        );
        while let Some(ev) = reader.next_event() {
            match ev.map_err(|e| crate::error::describe_mcap_error(&e))? {
                SummaryReadEvent::ReadRequest(n) => {
                    let got = f.read(reader.insert(n)).map_err(|e| e.to_string())?;
                    reader.notify_read(got);
                }
                SummaryReadEvent::SeekRequest(to) => {
                    let at = f.seek(to).map_err(|e| e.to_string())?;
                    reader.notify_seeked(at);
                }
            }
        }
        Ok(reader.finish())
    })();
    let summary = match summary {
        Ok(Some(s)) => s,
        Ok(None) => return problems.push("no summary section (not indexed)".into()),
        Err(e) => return problems.push(format!("summary section unreadable: {e}")),
    };
    match &summary.stats {
        None => problems.push("summary has no statistics record".into()),
        Some(st) => {
            if st.message_count != r.messages {
                problems.push(format!(
                    "statistics count {} messages, the data section holds {}",
                    st.message_count, r.messages
                ));
            }
            if st.chunk_count != r.chunks {
                problems.push(format!(
                    "statistics count {} chunks, the data section holds {}",
                    st.chunk_count, r.chunks
                ));
            }
            for (cid, count) in &st.channel_message_counts {
                let topic = summary
                    .channels
                    .get(cid)
                    .map(|c| c.topic.clone())
                    .unwrap_or_default();
                let seen = r.topic_counts.get(&topic).copied().unwrap_or(0);
                if *count != seen {
                    problems.push(format!("statistics count {count} messages on {topic}, the data section holds {seen}"));
                }
            }
        }
    }
    if summary.chunk_indexes.len() != r.chunks as usize {
        problems.push(format!(
            "{} chunk indexes for {} chunks",
            summary.chunk_indexes.len(),
            r.chunks
        ));
    }
    for w in summary.chunk_indexes.windows(2) {
        if w[1].chunk_start_offset <= w[0].chunk_start_offset {
            problems.push("chunk indexes are not in file order".into());
            break;
        }
    }
    for ci in &summary.chunk_indexes {
        if ci.message_start_time > ci.message_end_time {
            problems.push(format!(
                "chunk at {} ends before it starts",
                ci.chunk_start_offset
            ));
        }
        if ci.chunk_start_offset.saturating_add(ci.chunk_length) > r.file_bytes {
            problems.push(format!(
                "chunk index at {} points past the end of the file",
                ci.chunk_start_offset
            ));
        }
    }
}
