use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::path::{Component, Path, PathBuf};

use base64::Engine as _;
use cleartrace_schemas::ingest::{IngestImage, IngestLine, IngestStep};
use cleartrace_schemas::{
    topics, AbsentPart, CameraInfo, ContentPart, Image, ImageFormat, Observation, Prompt,
    StepAction, StepOutcome, StepRecord, Trajectory,
};

use crate::durable::{commit_file, Durability};
use crate::error::{io_err, RecordError, Result};
use crate::write::{RecordOptions, RecordSummary, Recorder};

/// Options of [`ingest_jsonl`].
#[derive(Debug, Clone, Default)]
pub struct IngestOptions {
    /// Directory that image paths are relative to; paths may not leave it.
    pub images_dir: Option<PathBuf>,
    /// Longest accepted line, in bytes. Default 64 MiB.
    pub max_line_bytes: Option<usize>,
}

const DEFAULT_MAX_LINE: usize = 64 << 20;

/// Converts a JSON Lines episode (header line, one line per step, outcome
/// line; docs/FORMAT.md) into an MCAP recording at `output`.
///
/// Errors name the input file and line. The output is written to a
/// temporary file and moved into place only when the whole episode was
/// converted, so a bad input never leaves a half-written recording behind.
pub fn ingest_jsonl(
    input: impl AsRef<Path>,
    output: impl AsRef<Path>,
    opts: &IngestOptions,
) -> Result<RecordSummary> {
    let (input, output) = (input.as_ref(), output.as_ref());
    let tmp = output.with_extension("mcap.partial");
    let result = ingest_inner(input, &tmp, opts);
    match result {
        Ok(summary) => {
            commit_file(&tmp, output, Durability::Episode)?;
            Ok(RecordSummary {
                path: output.to_path_buf(),
                ..summary
            })
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

fn ingest_inner(input: &Path, tmp: &Path, opts: &IngestOptions) -> Result<RecordSummary> {
    let file = File::open(input).map_err(io_err(input))?;
    let max_line = opts.max_line_bytes.unwrap_or(DEFAULT_MAX_LINE);
    let mut reader = BufReader::new(file);
    let err = |line: usize, message: String| RecordError::Ingest {
        path: input.to_path_buf(),
        line,
        message,
    };
    let images_dir = match &opts.images_dir {
        Some(d) => {
            let bad = |message: String| RecordError::Invalid {
                path: d.clone(),
                message,
            };
            let meta = std::fs::metadata(d)
                .map_err(|e| bad(format!("--images: {}", crate::error::describe_io(&e))))?;
            if !meta.is_dir() {
                return Err(bad(
                    "--images names a file; it must be the directory the image paths are relative to".into(),
                ));
            }
            Some(d.canonicalize().map_err(io_err(d))?)
        }
        None => None,
    };
    let mut recorder: Option<Recorder> = None;
    let result = read_lines(
        &mut reader,
        input,
        max_line,
        images_dir.as_deref(),
        tmp,
        &mut recorder,
    );
    match result {
        Ok((outcome, at)) => {
            let rec = recorder.ok_or_else(|| err(1, "no header line".into()))?;
            let summary = rec.finish(&outcome).map_err(|e| err(at, strip_path(&e)))?;
            // What validate would refuse is refused here, before the file
            // takes the output's name: an outcome that contradicts the
            // steps (a lift, a time, a count) is named by its line.
            let report = crate::validate_file(tmp);
            if let Some(p) = report.problems.first() {
                let more = report.problems.len() - 1;
                return Err(err(
                    at,
                    format!(
                        "the episode would not be valid: {p}{}",
                        if more > 0 {
                            format!(" (and {more} more problem(s))")
                        } else {
                            String::new()
                        }
                    ),
                ));
            }
            Ok(summary)
        }
        Err(e) => {
            // The output is discarded; close it quietly.
            if let Some(rec) = recorder {
                let _ = rec.abandon();
            }
            Err(e)
        }
    }
}

fn read_lines(
    reader: &mut BufReader<File>,
    input: &Path,
    max_line: usize,
    images_dir: Option<&Path>,
    tmp: &Path,
    recorder: &mut Option<Recorder>,
) -> Result<(cleartrace_schemas::EpisodeOutcome, usize)> {
    let err = |line: usize, message: String| RecordError::Ingest {
        path: input.to_path_buf(),
        line,
        message,
    };
    let mut buf = Vec::new();
    let mut line_no = 0usize;
    let mut finished = None;
    loop {
        buf.clear();
        let n = (&mut *reader)
            .take(max_line as u64 + 1)
            .read_until(b'\n', &mut buf)
            .map_err(io_err(input))?;
        if n == 0 {
            break;
        }
        line_no += 1;
        if buf.len() > max_line {
            return Err(err(
                line_no,
                format!("line is longer than {max_line} bytes"),
            ));
        }
        let text =
            std::str::from_utf8(&buf).map_err(|e| err(line_no, format!("not UTF-8: {e}")))?;
        if text.trim().is_empty() {
            continue;
        }
        if finished.is_some() {
            return Err(err(line_no, "content after the outcome line".into()));
        }
        let line: IngestLine = serde_json::from_str(text)
            .map_err(|e| err(line_no, format!("not a valid ingest line: {e}")))?;
        match line {
            IngestLine::Header(h) => {
                if recorder.is_some() {
                    return Err(err(line_no, "a second header line".into()));
                }
                *recorder = Some(
                    // Synced once, before the rename into place.
                    RecordOptions::default()
                        .durability(Durability::None)
                        .create(tmp, &h)
                        .map_err(|e| err(line_no, e.to_string()))?,
                );
            }
            IngestLine::Step(s) => {
                let rec = recorder
                    .as_mut()
                    .ok_or_else(|| err(line_no, "a step line before the header line".into()))?;
                let step = convert_step(*s, images_dir).map_err(|m| err(line_no, m))?;
                rec.write_step(&step)
                    .map_err(|e| err(line_no, strip_path(&e)))?;
            }
            IngestLine::Outcome(o) => {
                if recorder.is_none() {
                    return Err(err(
                        line_no,
                        "an outcome line before the header line".into(),
                    ));
                }
                finished = Some((*o, line_no));
            }
        }
    }
    if recorder.is_none() {
        return Err(err(line_no.max(1), "no header line".into()));
    }
    finished.ok_or_else(|| {
        err(
            line_no,
            "no outcome line (the episode is not finished)".into(),
        )
    })
}

/// Recorder errors name the temporary file; the ingest error names the input instead.
fn strip_path(e: &RecordError) -> String {
    match e {
        RecordError::InvalidStep { step, message, .. } => format!("step {step}: {message}"),
        RecordError::Integrity { message, .. } | RecordError::Invalid { message, .. } => {
            message.clone()
        }
        other => other.to_string(),
    }
}

fn convert_step(
    s: IngestStep,
    images_dir: Option<&Path>,
) -> std::result::Result<StepRecord, String> {
    let image = match &s.image {
        Some(i) => Some(load_image(i, images_dir, "image")?),
        None => None,
    };
    let depth = match &s.depth {
        Some(d) => Some(load_image(d, images_dir, "depth")?),
        None => None,
    };
    step_record(s, image, depth)
}

/// Builds the step record of an ingest step whose image bytes (and depth
/// buffer) were read already: image references, the prompt hash and the
/// final digest are computed, as `record ingest` does. A step without an
/// image, a camera or objects records each as absent (docs/FORMAT.md,
/// "Absent parts"), never as a measured blank.
pub fn step_record(
    s: IngestStep,
    image: Option<Image>,
    depth: Option<Image>,
) -> std::result::Result<StepRecord, String> {
    let mut absent = Vec::new();
    let image = image.unwrap_or_else(|| {
        absent.push(AbsentPart::Image);
        Image::absent()
    });
    let camera = s.camera.unwrap_or_else(|| {
        absent.push(AbsentPart::Camera);
        CameraInfo::absent()
    });
    let objects = s.objects.unwrap_or_else(|| {
        absent.push(AbsentPart::ObjectPoses);
        Vec::new()
    });
    absent.sort();
    if image.format == ImageFormat::Depth32F {
        return Err(
            "image: format 32fc1 is for depth; the camera image must be png or jpeg".into(),
        );
    }
    if depth
        .as_ref()
        .is_some_and(|d| d.format != ImageFormat::Depth32F)
    {
        return Err("depth: format must be 32fc1".into());
    }
    let image_ref = image.reference(topics::CAMERA_RGB);
    let mut messages = s.prompt.messages;
    for m in &mut messages {
        for part in &mut m.content {
            if let ContentPart::ImageUrl { image_sha256, .. } = part {
                if image_sha256.is_empty() {
                    image_sha256.clone_from(&image_ref.sha256);
                }
            }
        }
    }
    if s.vlm.step != s.step {
        return Err(format!(
            "vlm.step is {} on the line of step {}",
            s.vlm.step, s.step
        ));
    }
    let final_digest = s.samples.last().map(|x| x.digest).unwrap_or_default();
    Ok(StepRecord {
        observation: Observation {
            step: s.step,
            t_ns: s.t_ns,
            objects,
            camera,
            image: image_ref,
            depth: depth.as_ref().map(|d| d.reference(topics::CAMERA_DEPTH)),
            absent,
        },
        image,
        depth,
        prompt: Prompt::new(s.step, s.prompt.template_version, messages),
        vlm: s.vlm,
        action: StepAction {
            step: s.step,
            action: s.action,
            reason: s.reason,
            error: s.error,
            warnings: s.warnings,
            tool_call: None,
        },
        trajectory: Trajectory {
            step: s.step,
            control_rate_hz: s.control_rate_hz,
            samples: s.samples,
            final_digest,
        },
        outcome: StepOutcome {
            step: s.step,
            feedback: s.feedback,
            t_end_ns: s.t_end_ns,
            target_lift_m: s.target_lift_m,
            knocked_out: s.knocked_out,
            knocked_out_t_ns: Vec::new(),
            objects_after: s.objects_after,
        },
    })
}

/// Resolves `rel` below `dir`, refusing absolute paths, `..` and links that lead outside.
fn confined(dir: &Path, rel: &str) -> std::result::Result<PathBuf, String> {
    let p = Path::new(rel);
    if p.is_absolute()
        || p.components()
            .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(format!(
            "image path {rel:?} must be relative to --images and may not contain `..`"
        ));
    }
    let full = dir.join(p).canonicalize().map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => {
            format!("image {rel:?} is not in --images {}", dir.display())
        }
        _ => format!("image {rel:?} in --images {}: {e}", dir.display()),
    })?;
    if !full.starts_with(dir) {
        return Err(format!("image path {rel:?} leads outside --images"));
    }
    Ok(full)
}

const MAX_IMAGE_BYTES: u64 = 64 << 20;

fn load_image(
    img: &IngestImage,
    images_dir: Option<&Path>,
    what: &str,
) -> std::result::Result<Image, String> {
    let data = match (&img.path, &img.base64) {
        (Some(_), Some(_)) => return Err(format!("{what}: give either path or base64, not both")),
        (None, None) => return Err(format!("{what}: needs path or base64")),
        (None, Some(b64)) => base64::engine::general_purpose::STANDARD
            .decode(b64.as_bytes())
            .map_err(|e| format!("{what}: base64: {e}"))?,
        (Some(rel), None) => {
            let dir = images_dir
                .ok_or_else(|| format!("{what}: path {rel:?} given but no --images directory"))?;
            let full = confined(dir, rel)?;
            let f = File::open(&full).map_err(|e| format!("{what} {rel:?}: {e}"))?;
            let mut data = Vec::new();
            f.take(MAX_IMAGE_BYTES + 1)
                .read_to_end(&mut data)
                .map_err(|e| format!("{what} {rel:?}: {e}"))?;
            if data.len() as u64 > MAX_IMAGE_BYTES {
                return Err(format!(
                    "{what} {rel:?}: larger than {MAX_IMAGE_BYTES} bytes"
                ));
            }
            data
        }
    };
    image_from_bytes(img.format, data, img.width, img.height, what)
}

/// Checks image bytes against their format and finds their size: a PNG's
/// from its header (`width` and `height`, when given, must agree), a JPEG's
/// and a depth buffer's from `width` and `height`.
pub fn image_from_bytes(
    format: ImageFormat,
    data: Vec<u8>,
    want_width: Option<u32>,
    want_height: Option<u32>,
    what: &str,
) -> std::result::Result<Image, String> {
    let (width, height) = match format {
        ImageFormat::Png => {
            let info = png::Decoder::new(std::io::Cursor::new(&data))
                .read_info()
                .map_err(|e| format!("{what}: not a PNG: {e}"))?;
            let (w, h) = (info.info().width, info.info().height);
            if want_width.is_some_and(|x| x != w) || want_height.is_some_and(|x| x != h) {
                return Err(format!(
                    "{what}: PNG is {w}x{h}, the width and height given say otherwise"
                ));
            }
            (w, h)
        }
        ImageFormat::Jpeg => match (want_width, want_height) {
            (Some(w), Some(h)) if data.starts_with(&[0xff, 0xd8]) => (w, h),
            (Some(_), Some(_)) => return Err(format!("{what}: not a JPEG")),
            _ => return Err(format!("{what}: jpeg images need width and height")),
        },
        ImageFormat::Depth32F => {
            let (w, h) = want_width
                .zip(want_height)
                .ok_or_else(|| format!("{what}: 32fc1 needs width and height"))?;
            let expected = u64::from(w) * u64::from(h) * 4;
            if data.len() as u64 != expected {
                return Err(format!(
                    "{what}: {} bytes, a {w}x{h} 32fc1 buffer has {expected}",
                    data.len()
                ));
            }
            (w, h)
        }
    };
    Ok(Image {
        format,
        width,
        height,
        data,
    })
}
