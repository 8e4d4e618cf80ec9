//! `cleartrace._native`: the Rust side of the Python package.
//!
//! The Python layer (python/cleartrace/) turns dicts and numpy arrays into
//! what these functions take: the small parts of a step as JSON text, the
//! image as bytes, and each trajectory column as one little-endian buffer. So
//! a trajectory crosses the boundary as a handful of buffers, never as one
//! Python object per sample, and everything else (schema checks, PNG
//! encoding, JSON and zstd, the file's crash safety) is the Rust recorder's.

use std::path::PathBuf;
use std::sync::Mutex;

use cleartrace_record::durable::Durability;
use cleartrace_record::{image_from_bytes, step_record, RecordOptions, RecordSummary};
use cleartrace_schemas::ingest::IngestStep;
use cleartrace_schemas::{
    Digest, EpisodeHeader, EpisodeOutcome, Image, ImageFormat, LinkContact, ObjectPose, Pose3,
    StepRecord, Termination, TrajectorySample,
};
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyBytes, PyDict, PyList};
use serde_json::{json, Value};

pyo3::create_exception!(
    _native,
    CleartraceError,
    PyException,
    "An error of cleartrace: a bad file, a bad step, a failed replay. The message is the command line's."
);

fn err(message: impl std::fmt::Display) -> PyErr {
    CleartraceError::new_err(message.to_string())
}

fn anyhow_err(e: anyhow::Error) -> PyErr {
    CleartraceError::new_err(cleartrace_api::error_chain(&e))
}

fn json_text(v: &impl serde::Serialize) -> PyResult<String> {
    serde_json::to_string(v).map_err(err)
}

fn now_unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// The episode header from the user's dict, with what a Python user need not
/// say filled in: the format version, the creation time, the robot, the
/// software, the planner, and (when no scene is given) a scene marked absent.
fn header_with_defaults(text: &str) -> Result<EpisodeHeader, String> {
    let mut v: Value =
        serde_json::from_str(text).map_err(|e| format!("header is not valid JSON: {e}"))?;
    let obj = v
        .as_object_mut()
        .ok_or_else(|| "header must be a dict".to_string())?;
    let mut default = |key: &str, value: Value| {
        obj.entry(key).or_insert(value);
    };
    default(
        "format_version",
        json!(cleartrace_schemas::FORMAT_VERSION.to_string()),
    );
    default("created_unix_ns", json!(now_unix_ns()));
    default("source", json!("external"));
    default(
        "robot",
        serde_json::to_value(cleartrace_schemas::RobotDescription::default()).unwrap_or_default(),
    );
    default("method", json!("full"));
    default(
        "planner",
        json!({"kind": "external", "max_steps": 0, "max_replans": 0}),
    );
    default(
        "software",
        json!({"name": "cleartrace-python", "version": env!("CARGO_PKG_VERSION")}),
    );
    default("seed", json!(0));
    if !obj.contains_key("scene") {
        obj.insert(
            "scene".into(),
            json!({
                "benchmark": "external", "scene_id": "external",
                "target": {"name": "", "object_id": "", "pose": {"x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0}},
                "obstacles": [], "level": 0, "scene_index": 0,
            }),
        );
        let absent = obj.entry("absent").or_insert(json!([]));
        if let Some(a) = absent.as_array_mut() {
            if !a.iter().any(|x| x == "scene") {
                a.push(json!("scene"));
            }
        }
    }
    if !obj.contains_key("episode_id") {
        return Err("header: episode_id is required".into());
    }
    serde_json::from_value(v).map_err(|e| format!("header: {e}"))
}

/// A column buffer of `n` little-endian values of `size` bytes.
fn column(cols: &Bound<'_, PyDict>, key: &str) -> PyResult<Option<Vec<u8>>> {
    match cols.get_item(key)? {
        None => Ok(None),
        Some(v) if v.is_none() => Ok(None),
        Some(v) => {
            let b = v
                .cast::<PyBytes>()
                .map_err(|_| err(format!("trajectory column {key} must be bytes")))?;
            Ok(Some(b.as_bytes().to_vec()))
        }
    }
}

fn usize_item(cols: &Bound<'_, PyDict>, key: &str) -> PyResult<usize> {
    cols.get_item(key)?
        .ok_or_else(|| err(format!("trajectory: {key} is missing")))?
        .extract::<usize>()
        .map_err(|_| err(format!("trajectory: {key} must be a non-negative integer")))
}

fn strings(cols: &Bound<'_, PyDict>, key: &str) -> PyResult<Vec<String>> {
    match cols.get_item(key)? {
        None => Ok(Vec::new()),
        Some(v) => v
            .extract::<Vec<String>>()
            .map_err(|_| err(format!("trajectory: {key} must be a list of str"))),
    }
}

fn f64s(b: &[u8]) -> impl Iterator<Item = f64> + '_ {
    b.chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
}

fn u64s(b: &[u8]) -> impl Iterator<Item = u64> + '_ {
    b.chunks_exact(8)
        .map(|c| u64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
}

fn u32s(b: &[u8]) -> impl Iterator<Item = u32> + '_ {
    b.chunks_exact(4)
        .map(|c| u32::from_le_bytes(c.try_into().unwrap_or([0; 4])))
}

fn f32s(b: &[u8]) -> impl Iterator<Item = f32> + '_ {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap_or([0; 4])))
}

fn pose7(v: &[f64]) -> Pose3 {
    Pose3 {
        translation_m: [v[0], v[1], v[2]],
        rotation_xyzw: [v[3], v[4], v[5], v[6]],
    }
}

fn check_len(key: &str, got: usize, want: usize, item: usize) -> PyResult<()> {
    if got != want * item {
        return Err(err(format!(
            "trajectory column {key}: {} values, expected {want}",
            got / item.max(1)
        )));
    }
    Ok(())
}

/// Trajectory samples from the columns the Python layer sends (see
/// `Trajectory` in `cleartrace/_types.py` for the layout).
fn samples_from_columns(cols: &Bound<'_, PyDict>) -> PyResult<Vec<TrajectorySample>> {
    let n = usize_item(cols, "n")?;
    let joints = usize_item(cols, "joints")?;
    let need = |key: &str| -> PyResult<Vec<u8>> {
        column(cols, key)?.ok_or_else(|| err(format!("trajectory: {key} is missing")))
    };
    let t_ns = need("t_ns")?;
    check_len("t_ns", t_ns.len(), n, 8)?;
    let q = need("q_rad")?;
    check_len("q_rad", q.len(), n * joints, 8)?;
    let tcp = need("world_from_tcp")?;
    check_len("world_from_tcp", tcp.len(), n * 7, 8)?;
    let target = need("world_from_target")?;
    check_len("world_from_target", target.len(), n * 7, 8)?;
    let finger = column(cols, "finger_contacts")?;
    if let Some(f) = &finger {
        check_len("finger_contacts", f.len(), n, 4)?;
    }
    let digest = column(cols, "digest")?;
    if let Some(d) = &digest {
        check_len("digest", d.len(), n, 8)?;
    }
    let geo_width = match cols.get_item("geograsp_width")? {
        Some(v) => v.extract::<usize>().unwrap_or(0),
        None => 0,
    };
    let geograsp = column(cols, "geograsp")?;
    if let Some(g) = &geograsp {
        check_len("geograsp", g.len(), n * geo_width, 4)?;
    }

    let q: Vec<f64> = f64s(&q).collect();
    let tcp: Vec<f64> = f64s(&tcp).collect();
    let target: Vec<f64> = f64s(&target).collect();
    let geo: Vec<f32> = geograsp
        .as_deref()
        .map(|g| f32s(g).collect())
        .unwrap_or_default();
    let mut samples: Vec<TrajectorySample> = u64s(&t_ns)
        .enumerate()
        .map(|(i, t)| TrajectorySample {
            t_ns: t,
            q_rad: q[i * joints..(i + 1) * joints].to_vec(),
            world_from_tcp: pose7(&tcp[i * 7..i * 7 + 7]),
            world_from_target: pose7(&target[i * 7..i * 7 + 7]),
            finger_contacts: 0,
            digest: Digest(0),
            geograsp: None,
            obstacle_contacts: Vec::new(),
            obstacle_poses: Vec::new(),
        })
        .collect();
    if let Some(f) = &finger {
        for (s, v) in samples.iter_mut().zip(u32s(f)) {
            s.finger_contacts = v;
        }
    }
    if let Some(d) = &digest {
        for (s, v) in samples.iter_mut().zip(u64s(d)) {
            s.digest = Digest(v);
        }
    }
    if geo_width > 0 && !geo.is_empty() {
        for (i, s) in samples.iter_mut().enumerate() {
            let row = &geo[i * geo_width..(i + 1) * geo_width];
            if !row.iter().all(|x| x.is_nan()) {
                s.geograsp = Some(row.to_vec());
            }
        }
    }

    // Obstacle poses: rows at some samples, one pose per named obstacle, NaN
    // where an obstacle has no pose.
    let names = strings(cols, "obstacle_names")?;
    if let Some(rows) = column(cols, "obstacle_pose_index")? {
        let rows: Vec<u64> = u64s(&rows).collect();
        let poses = need("obstacle_poses")?;
        check_len(
            "obstacle_poses",
            poses.len(),
            rows.len() * names.len() * 7,
            8,
        )?;
        let poses: Vec<f64> = f64s(&poses).collect();
        for (r, &i) in rows.iter().enumerate() {
            let s = samples.get_mut(i as usize).ok_or_else(|| {
                err(format!(
                    "trajectory: obstacle_pose_index {i} is past the last sample"
                ))
            })?;
            for (m, name) in names.iter().enumerate() {
                let p = &poses[(r * names.len() + m) * 7..(r * names.len() + m) * 7 + 7];
                if p.iter().all(|x| x.is_nan()) {
                    continue;
                }
                s.obstacle_poses.push(ObjectPose {
                    name: name.clone(),
                    world_from_object: pose7(p),
                });
            }
        }
    }

    // Contacts: one row per (sample, object, link).
    if let Some(at) = column(cols, "contact_sample")? {
        let at: Vec<u64> = u64s(&at).collect();
        let objects = strings(cols, "contact_objects")?;
        let links = strings(cols, "contact_links")?;
        let obj = need("contact_object")?;
        let link = need("contact_link")?;
        let force = need("contact_force_n")?;
        check_len("contact_object", obj.len(), at.len(), 4)?;
        check_len("contact_link", link.len(), at.len(), 4)?;
        check_len("contact_force_n", force.len(), at.len(), 8)?;
        for (((i, o), l), f) in at.iter().zip(u32s(&obj)).zip(u32s(&link)).zip(f64s(&force)) {
            let name = |table: &[String], k: u32, what: &str| {
                table
                    .get(k as usize)
                    .cloned()
                    .ok_or_else(|| err(format!("trajectory: {what} {k} is not in its name table")))
            };
            let contact = LinkContact {
                object: name(&objects, o, "contact_object")?,
                link: name(&links, l, "contact_link")?,
                force_n: f,
            };
            samples
                .get_mut(*i as usize)
                .ok_or_else(|| {
                    err(format!(
                        "trajectory: contact_sample {i} is past the last sample"
                    ))
                })?
                .obstacle_contacts
                .push(contact);
        }
    }
    Ok(samples)
}

fn durability(name: &str) -> PyResult<Durability> {
    match name {
        "step" => Ok(Durability::Step),
        "episode" => Ok(Durability::Episode),
        "none" => Ok(Durability::None),
        other => Err(err(format!(
            "durability must be step, episode or none, not {other:?}"
        ))),
    }
}

fn summary_json(s: &RecordSummary) -> Value {
    json!({
        "path": s.path,
        "steps": s.steps,
        "messages": s.messages,
        "chunks": s.chunks,
        "bytes": s.bytes,
    })
}

/// What the recorder keeps to write an honest outcome for a loop that
/// stopped on an exception.
struct Seen {
    last_lift_m: f64,
    max_lift_m: f64,
    episode_time_s: f64,
    started: std::time::Instant,
    /// The target's height at the first observation.
    target_z0: Option<f64>,
    /// Samples in the current run at or above the success height, and the longest run.
    run: u32,
    best: u32,
    control_rate_hz: f64,
}

/// The success rule's height (docs/FORMAT.md, "hold time").
const HOLD_HEIGHT_M: f64 = 0.15;

impl Seen {
    fn step(&mut self, r: &StepRecord) {
        self.last_lift_m = r.outcome.target_lift_m;
        self.max_lift_m = self.max_lift_m.max(r.outcome.target_lift_m);
        self.episode_time_s = r.outcome.t_end_ns as f64 * 1e-9;
        if self.target_z0.is_none() {
            self.target_z0 = r
                .observation
                .objects
                .iter()
                .find(|o| o.role == cleartrace_schemas::ObjectRole::Target)
                .map(|o| o.world_from_object.translation_m[2])
                .or_else(|| {
                    r.trajectory
                        .samples
                        .first()
                        .map(|s| s.world_from_target.translation_m[2])
                });
        }
        self.control_rate_hz = r.trajectory.control_rate_hz;
        let z0 = self.target_z0.unwrap_or(0.0);
        for s in &r.trajectory.samples {
            if s.world_from_target.translation_m[2] - z0 >= HOLD_HEIGHT_M {
                self.run += 1;
                self.best = self.best.max(self.run);
            } else {
                self.run = 0;
            }
        }
    }

    fn hold_time_s(&self) -> f64 {
        if self.control_rate_hz > 0.0 {
            f64::from(self.best) / self.control_rate_hz
        } else {
            0.0
        }
    }

    fn wall_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }
}

/// Writes one episode, step by step, with the Rust recorder.
#[pyclass(module = "cleartrace._native")]
struct Recorder {
    inner: Mutex<Option<cleartrace_record::Recorder>>,
    seen: Mutex<Seen>,
    path: PathBuf,
}

/// The recorder's lock is taken only with the interpreter released: a
/// thread that held it while waiting for the interpreter, and a thread that
/// held the interpreter while waiting for the lock, would wait for each
/// other forever.
impl Recorder {
    fn with<T: Send>(
        &self,
        py: Python<'_>,
        f: impl FnOnce(&mut cleartrace_record::Recorder) -> PyResult<T> + Send,
    ) -> PyResult<T> {
        py.detach(|| {
            let mut guard = self.inner.lock().map_err(|_| err("recorder poisoned"))?;
            let rec = guard.as_mut().ok_or_else(|| {
                err(format!(
                    "{}: recorder already finished",
                    self.path.display()
                ))
            })?;
            f(rec)
        })
    }

    fn take(&self, py: Python<'_>) -> PyResult<cleartrace_record::Recorder> {
        py.detach(|| {
            let mut guard = self.inner.lock().map_err(|_| err("recorder poisoned"))?;
            guard.take().ok_or_else(|| {
                err(format!(
                    "{}: recorder already finished",
                    self.path.display()
                ))
            })
        })
    }
}

#[pymethods]
impl Recorder {
    #[new]
    #[pyo3(signature = (path, header_json, durability = "step"))]
    fn new(path: PathBuf, header_json: &str, durability: &str) -> PyResult<Self> {
        let header = header_with_defaults(header_json)
            .map_err(|m| err(format!("{}: {m}", path.display())))?;
        let rec = RecordOptions::default()
            .durability(self::durability(durability)?)
            .create(&path, &header)
            .map_err(err)?;
        Ok(Recorder {
            inner: Mutex::new(Some(rec)),
            seen: Mutex::new(Seen {
                started: std::time::Instant::now(),
                last_lift_m: 0.0,
                max_lift_m: 0.0,
                episode_time_s: 0.0,
                target_z0: None,
                run: 0,
                best: 0,
                control_rate_hz: 0.0,
            }),
            path,
        })
    }

    /// The header as written, as JSON text.
    fn header_json(&self, py: Python<'_>) -> PyResult<String> {
        self.with(py, |r| json_text(r.header()))
    }

    #[getter]
    fn steps_written(&self, py: Python<'_>) -> PyResult<u32> {
        self.with(py, |r| Ok(r.steps_written()))
    }

    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }

    /// Writes one step. `step_json` is an ingest step (docs/FORMAT.md, "JSON
    /// Lines ingest") whose image holds only its `format` (and `width` and
    /// `height` for JPEG); the bytes come in `image`, or as raw RGB in `rgb`
    /// (height x width x 3) to be encoded as PNG. `columns` holds the
    /// trajectory when the step's `samples` are not in the JSON.
    #[pyo3(signature = (step_json, image = None, rgb = None, rgb_width = 0, rgb_height = 0, depth = None, columns = None))]
    #[allow(clippy::too_many_arguments)]
    fn write_step(
        &self,
        py: Python<'_>,
        step_json: &str,
        image: Option<&[u8]>,
        rgb: Option<&[u8]>,
        rgb_width: u32,
        rgb_height: u32,
        depth: Option<&[u8]>,
        columns: Option<Bound<'_, PyDict>>,
    ) -> PyResult<()> {
        let path = &self.path;
        let bad = |m: String| err(format!("{}: {m}", path.display()));
        // Decoded in two stages so that a refusal names the step and the
        // field, not a position in a JSON text the user never wrote.
        let value: Value =
            serde_json::from_str(step_json).map_err(|e| bad(format!("not a valid step: {e}")))?;
        let index = value.get("step").and_then(Value::as_u64);
        let mut s: IngestStep = serde_json::from_value(value).map_err(|e| {
            let at = index.map(|i| format!("step {i}: ")).unwrap_or_default();
            bad(format!(
                "{at}not a valid step: {e} (docs/PYTHON.md lists the fields a step needs)"
            ))
        })?;
        if let Some(cols) = &columns {
            if !s.samples.is_empty() {
                return Err(bad(format!(
                    "step {}: give the trajectory as samples or as arrays, not both",
                    s.step
                )));
            }
            s.samples = samples_from_columns(cols).map_err(|e| {
                bad(format!(
                    "step {}: {}",
                    s.step,
                    e.value(py).str().map(|x| x.to_string()).unwrap_or_default()
                ))
            })?;
        }
        let step_no = s.step;
        let at = |m: String| bad(format!("step {step_no}: {m}"));
        let described = s.image.as_ref().map(|i| (i.format, i.width, i.height));
        let depth_dims = s.depth.as_ref().map(|d| (d.width, d.height));
        let record = py.detach(|| -> Result<StepRecord, String> {
            let image = match (image, rgb, described) {
                (Some(bytes), None, Some((img_fmt, w, h))) => Some(image_from_bytes(
                    img_fmt,
                    bytes.to_vec(),
                    w,
                    h,
                    "image",
                )?),
                (None, None, None) => None,
                (None, Some(raw), Some(_)) => {
                    let want = rgb_width as usize * rgb_height as usize * 3;
                    if raw.len() != want || want == 0 {
                        return Err(format!(
                            "image: {} bytes of RGB, a {rgb_width}x{rgb_height} image has {want}",
                            raw.len()
                        ));
                    }
                    Some(Image {
                        format: ImageFormat::Png,
                        width: rgb_width,
                        height: rgb_height,
                        data: cleartrace_record::encode_png_rgb(raw, rgb_width, rgb_height),
                    })
                }
                _ => {
                    return Err(
                        "image: give the image bytes with their description, an RGB array, or no image at all".into(),
                    )
                }
            };
            let depth = match (depth, depth_dims) {
                (Some(d), Some((w, h))) => Some(image_from_bytes(
                    ImageFormat::Depth32F,
                    d.to_vec(),
                    w,
                    h,
                    "depth",
                )?),
                (None, None) => None,
                _ => return Err("depth: give both the depth buffer and its description".into()),
            };
            step_record(s, image, depth)
        });
        let mut record = record.map_err(at)?;
        if record.vlm.cache_key.is_empty() {
            record.vlm.cache_key =
                cleartrace_vlm::cache_key(&record.vlm.request, &record.prompt.messages);
        }
        self.with(py, |r| r.write_step(&record).map_err(err))?;
        if let Ok(mut seen) = self.seen.lock() {
            seen.step(&record);
        }
        Ok(())
    }

    /// Writes the episode outcome and closes the file; returns the summary as JSON.
    /// Fields left out default to what was recorded: `steps`, `replans` (0),
    /// the final and largest lift, the hold time (the longest run of samples
    /// with the target 15 cm above its first observed height), the episode
    /// and wall times, and an empty `message`.
    fn finish(&self, py: Python<'_>, outcome_json: &str) -> PyResult<String> {
        let bad = |m: String| err(format!("{}: {m}", self.path.display()));
        let mut v: Value = serde_json::from_str(outcome_json)
            .map_err(|e| bad(format!("outcome is not valid JSON: {e}")))?;
        let steps = self.with(py, |r| Ok(r.steps_written()))?;
        if let (Some(o), Ok(seen)) = (v.as_object_mut(), self.seen.lock()) {
            let mut default = |key: &str, value: Value| {
                o.entry(key).or_insert(value);
            };
            default("steps", json!(steps));
            default("replans", json!(0));
            default("final_target_lift_m", json!(seen.last_lift_m));
            default("max_target_lift_m", json!(seen.max_lift_m));
            default("hold_time_s", json!(seen.hold_time_s()));
            default("episode_time_s", json!(seen.episode_time_s));
            default("wall_time_s", json!(seen.wall_s()));
            default("message", json!(""));
        }
        let outcome: EpisodeOutcome =
            serde_json::from_value(v).map_err(|e| bad(format!("not a valid outcome: {e}")))?;
        let rec = self.take(py)?;
        let summary = py.detach(|| rec.finish(&outcome)).map_err(err)?;
        json_text(&summary_json(&summary))
    }

    /// Closes the file with an `interrupted` outcome that says why: what a
    /// `with` block does when the loop raises. Every step written stays.
    fn finish_interrupted(&self, py: Python<'_>, message: &str) -> PyResult<String> {
        let rec = self.take(py)?;
        let seen = self.seen.lock().map(|s| {
            (
                s.last_lift_m,
                s.max_lift_m,
                s.hold_time_s(),
                s.episode_time_s,
                s.wall_s(),
            )
        });
        let (last, max, hold, episode_s, wall_s) = seen.unwrap_or_default();
        let outcome = EpisodeOutcome {
            success: Some(false),
            termination: Termination::Interrupted,
            root_cause: None,
            steps: rec.steps_written(),
            replans: 0,
            final_target_lift_m: last,
            max_target_lift_m: max,
            hold_time_s: hold,
            episode_time_s: episode_s,
            wall_time_s: wall_s,
            message: message.to_string(),
        };
        let summary = py.detach(|| rec.finish(&outcome)).map_err(err)?;
        json_text(&summary_json(&summary))
    }

    /// Closes the file without an outcome.
    fn abandon(&self, py: Python<'_>) -> PyResult<String> {
        let rec = self.take(py)?;
        let summary = py.detach(|| rec.abandon()).map_err(err)?;
        json_text(&summary_json(&summary))
    }

    #[getter]
    fn finished(&self, py: Python<'_>) -> bool {
        py.detach(|| self.inner.lock().map(|g| g.is_none()).unwrap_or(true))
    }
}

fn bytearray<'py>(py: Python<'py>, data: &[u8]) -> Bound<'py, PyByteArray> {
    PyByteArray::new(py, data)
}

fn le_f64(values: impl Iterator<Item = f64>) -> Vec<u8> {
    values.flat_map(f64::to_le_bytes).collect()
}

/// The index of `name` in a name table, added at the end if new.
fn intern<'a>(table: &mut Vec<&'a str>, name: &'a str) -> usize {
    match table.iter().position(|x| *x == name) {
        Some(k) => k,
        None => {
            table.push(name);
            table.len() - 1
        }
    }
}

/// A trajectory's columns (the layout of `cleartrace/_types.py`, `Trajectory`).
fn columns_of<'py>(py: Python<'py>, samples: &[TrajectorySample]) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let n = samples.len();
    let joints = samples.first().map(|s| s.q_rad.len()).unwrap_or(0);
    if samples.iter().any(|s| s.q_rad.len() != joints) {
        return Err(err("trajectory: samples have different numbers of joints"));
    }
    d.set_item("n", n)?;
    d.set_item("joints", joints)?;
    let t: Vec<u8> = samples.iter().flat_map(|s| s.t_ns.to_le_bytes()).collect();
    d.set_item("t_ns", bytearray(py, &t))?;
    let q = le_f64(samples.iter().flat_map(|s| s.q_rad.iter().copied()));
    d.set_item("q_rad", bytearray(py, &q))?;
    let pose = |p: &Pose3| {
        let mut v = [0.0; 7];
        v[..3].copy_from_slice(&p.translation_m);
        v[3..].copy_from_slice(&p.rotation_xyzw);
        v
    };
    let tcp = le_f64(samples.iter().flat_map(|s| pose(&s.world_from_tcp)));
    d.set_item("world_from_tcp", bytearray(py, &tcp))?;
    let target = le_f64(samples.iter().flat_map(|s| pose(&s.world_from_target)));
    d.set_item("world_from_target", bytearray(py, &target))?;
    let finger: Vec<u8> = samples
        .iter()
        .flat_map(|s| s.finger_contacts.to_le_bytes())
        .collect();
    d.set_item("finger_contacts", bytearray(py, &finger))?;
    let digest: Vec<u8> = samples
        .iter()
        .flat_map(|s| s.digest.0.to_le_bytes())
        .collect();
    d.set_item("digest", bytearray(py, &digest))?;

    let geo_width = samples
        .iter()
        .filter_map(|s| s.geograsp.as_ref().map(Vec::len))
        .max()
        .unwrap_or(0);
    d.set_item("geograsp_width", geo_width)?;
    if geo_width > 0 {
        let mut g = Vec::with_capacity(n * geo_width * 4);
        for s in samples {
            for k in 0..geo_width {
                let v = s
                    .geograsp
                    .as_ref()
                    .and_then(|x| x.get(k).copied())
                    .unwrap_or(f32::NAN);
                g.extend_from_slice(&v.to_le_bytes());
            }
        }
        d.set_item("geograsp", bytearray(py, &g))?;
    }

    // Obstacle poses: the names in order of first appearance.
    let mut names: Vec<&str> = Vec::new();
    let mut rows = Vec::new();
    for (i, s) in samples.iter().enumerate() {
        if s.obstacle_poses.is_empty() {
            continue;
        }
        rows.push(i);
        for p in &s.obstacle_poses {
            intern(&mut names, &p.name);
        }
    }
    let mut poses = vec![f64::NAN; rows.len() * names.len() * 7];
    for (r, &i) in rows.iter().enumerate() {
        for p in &samples[i].obstacle_poses {
            let m = intern(&mut names, &p.name);
            let at = (r * names.len() + m) * 7;
            poses[at..at + 7].copy_from_slice(&pose(&p.world_from_object));
        }
    }
    d.set_item("obstacle_names", PyList::new(py, &names)?)?;
    let idx: Vec<u8> = rows
        .iter()
        .flat_map(|&i| (i as u64).to_le_bytes())
        .collect();
    d.set_item("obstacle_pose_index", bytearray(py, &idx))?;
    d.set_item("obstacle_poses", bytearray(py, &le_f64(poses.into_iter())))?;

    // Contacts, with name tables for objects and links.
    let mut objects: Vec<&str> = Vec::new();
    let mut links: Vec<&str> = Vec::new();
    let (mut at, mut obj, mut link, mut force) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (i, s) in samples.iter().enumerate() {
        for c in &s.obstacle_contacts {
            let o = intern(&mut objects, &c.object);
            let l = intern(&mut links, &c.link);
            at.extend_from_slice(&(i as u64).to_le_bytes());
            obj.extend_from_slice(&(o as u32).to_le_bytes());
            link.extend_from_slice(&(l as u32).to_le_bytes());
            force.extend_from_slice(&c.force_n.to_le_bytes());
        }
    }
    d.set_item("contact_objects", PyList::new(py, &objects)?)?;
    d.set_item("contact_links", PyList::new(py, &links)?)?;
    d.set_item("contact_sample", bytearray(py, &at))?;
    d.set_item("contact_object", bytearray(py, &obj))?;
    d.set_item("contact_link", bytearray(py, &link))?;
    d.set_item("contact_force_n", bytearray(py, &force))?;
    Ok(d)
}

/// The small parts of a step as JSON: everything but the image bytes and
/// the trajectory samples.
fn step_meta(step: &StepRecord) -> Value {
    let image = |i: &Image| json!({"format": i.format, "width": i.width, "height": i.height});
    json!({
        "observation": step.observation,
        "image": image(&step.image),
        "depth": step.depth.as_ref().map(image),
        "prompt": step.prompt,
        "vlm": step.vlm,
        "action": step.action,
        "trajectory": {
            "step": step.trajectory.step,
            "control_rate_hz": step.trajectory.control_rate_hz,
            "final_digest": step.trajectory.final_digest,
        },
        "outcome": step.outcome,
    })
}

/// Reads a whole episode. Returns `(header_json, outcome_json or None,
/// report_json, steps)`, each step `(meta_json, image, depth, columns)`.
#[pyfunction]
fn read_episode<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let ep = py
        .detach(|| cleartrace_record::read_episode(&path))
        .map_err(err)?;
    let out = PyDict::new(py);
    out.set_item("path", &ep.path)?;
    out.set_item("header", json_text(&ep.header)?)?;
    out.set_item("outcome", ep.outcome.as_ref().map(json_text).transpose()?)?;
    out.set_item("damage", ep.report.damage.clone())?;
    out.set_item("problems", ep.report.problems.clone())?;
    let steps = PyList::empty(py);
    for step in &ep.steps {
        let s = PyDict::new(py);
        s.set_item("meta", json_text(&step_meta(step))?)?;
        s.set_item("image", PyBytes::new(py, &step.image.data))?;
        s.set_item(
            "depth",
            step.depth.as_ref().map(|d| PyBytes::new(py, &d.data)),
        )?;
        s.set_item("columns", columns_of(py, &step.trajectory.samples)?)?;
        steps.append(s)?;
    }
    out.set_item("steps", steps)?;
    Ok(out)
}

/// Decodes a PNG into `(width, height, channels, pixels)` (8-bit, no palette).
#[pyfunction]
fn decode_png<'py>(
    py: Python<'py>,
    data: &[u8],
) -> PyResult<(u32, u32, u32, Bound<'py, PyByteArray>)> {
    let mut decoder = png::Decoder::new(std::io::Cursor::new(data));
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder
        .read_info()
        .map_err(|e| err(format!("not a PNG: {e}")))?;
    let mut buf = vec![0; reader.output_buffer_size().unwrap_or(0)];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| err(format!("not a PNG: {e}")))?;
    let channels = info.color_type.samples() as u32;
    buf.truncate(info.buffer_size());
    Ok((
        info.width,
        info.height,
        channels,
        PyByteArray::new(py, &buf),
    ))
}

/// `cleartrace inspect --json` of one file.
#[pyfunction]
fn inspect(py: Python<'_>, path: PathBuf) -> PyResult<String> {
    let v = py
        .detach(|| cleartrace_api::inspect(&path))
        .map_err(anyhow_err)?;
    json_text(&v)
}

/// `cleartrace validate` of one file.
#[pyfunction]
fn validate(py: Python<'_>, path: PathBuf) -> PyResult<String> {
    let v = py
        .detach(|| cleartrace_api::validate(&path))
        .map_err(anyhow_err)?;
    json_text(&v)
}

/// `cleartrace analyze export`; returns `dataset.json` as JSON text.
#[pyfunction]
#[pyo3(signature = (runs, out, append = false, run_name = None, taxonomy_config = None, jobs = None))]
fn export(
    py: Python<'_>,
    runs: Vec<PathBuf>,
    out: PathBuf,
    append: bool,
    run_name: Option<String>,
    taxonomy_config: Option<PathBuf>,
    jobs: Option<usize>,
) -> PyResult<String> {
    let req = cleartrace_api::ExportRequest {
        runs,
        out,
        jobs,
        taxonomy_config,
        append,
        run_name,
        shard: None,
    };
    let v = py
        .detach(|| cleartrace_api::export(req))
        .map_err(anyhow_err)?;
    json_text(&v)
}

/// `cleartrace replay FILE --json`.
#[pyfunction]
#[pyo3(signature = (path, mode = "strict", out = None))]
fn replay(py: Python<'_>, path: PathBuf, mode: &str, out: Option<PathBuf>) -> PyResult<String> {
    let v = py
        .detach(|| cleartrace_api::replay(&path, mode, out.as_deref()))
        .map_err(anyhow_err)?;
    json_text(&v)
}

/// Runs the command line (`argv[0]` is the program name); returns its exit code.
#[pyfunction]
fn run_cli(py: Python<'_>, argv: Vec<String>) -> u8 {
    py.detach(|| cleartrace::run_from(argv))
}

/// Paths of every `*.mcap` below the given files and directories, as the
/// command line finds them.
#[pyfunction]
fn mcap_files(paths: Vec<PathBuf>) -> PyResult<Vec<PathBuf>> {
    cleartrace_api::mcap_files(&paths).map_err(anyhow_err)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("CleartraceError", m.py().get_type::<CleartraceError>())?;
    m.add(
        "FORMAT_VERSION",
        cleartrace_schemas::FORMAT_VERSION.to_string(),
    )?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<Recorder>()?;
    m.add_function(wrap_pyfunction!(read_episode, m)?)?;
    m.add_function(wrap_pyfunction!(decode_png, m)?)?;
    m.add_function(wrap_pyfunction!(inspect, m)?)?;
    m.add_function(wrap_pyfunction!(validate, m)?)?;
    m.add_function(wrap_pyfunction!(export, m)?)?;
    m.add_function(wrap_pyfunction!(replay, m)?)?;
    m.add_function(wrap_pyfunction!(run_cli, m)?)?;
    m.add_function(wrap_pyfunction!(mcap_files, m)?)?;
    Ok(())
}
