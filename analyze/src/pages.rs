//! Episode pages and failure examples: what a report shows of the
//! recordings themselves. One self-contained HTML page per chosen episode
//! (a filmstrip of its camera frames, each step's action, reason, feedback
//! and error labels, plots over its trajectory), an index of every episode
//! by Table I cell, and for the report, up to N examples of every root
//! cause and step-error label with the frames before and after the step.
//! Everything comes from the recordings the dataset names; a recording
//! that is gone is said to be gone.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};

use base64::Engine as _;
use cleartrace_record::Episode;
use cleartrace_schemas::{sha256_hex, Image, ImageFormat, ObjectRole, StepRecord};

use crate::dataset::partition_name;
use crate::error::{AnalyzeError, Result};
use crate::query::{Dataset, EpisodeRef};
use crate::render::escape;
use crate::svg;
use crate::taxonomy::ROOT_CAUSES;

/// Which episodes get a page of their own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Selection {
    All,
    Failed,
    /// Only the report's examples.
    Examples,
}

impl Selection {
    /// The default: every episode up to 200, only the examples above.
    pub fn default_for(episodes: usize) -> Selection {
        if episodes > 200 {
            Selection::Examples
        } else {
            Selection::All
        }
    }
}

#[derive(Debug, Clone)]
pub struct PagesOptions {
    pub selection: Selection,
    /// Examples per root cause and per step-error label.
    pub per_group: usize,
    /// Seeds the choice of examples (the same seed, the same examples).
    pub seed: u64,
    pub jobs: usize,
}

impl Default for PagesOptions {
    fn default() -> Self {
        PagesOptions {
            selection: Selection::Examples,
            per_group: 3,
            seed: 0,
            jobs: cleartrace_record::parallel::jobs_or_all_cores(None),
        }
    }
}

/// What the pages add to `report.html`.
#[derive(Debug, Clone, Default)]
pub struct HtmlExtras {
    /// Table I cell (target, level, method) to the index of its episodes.
    pub table1_links: BTreeMap<(String, i32, String), String>,
    /// The "Failure examples" section.
    pub examples_html: String,
    /// Episode pages written.
    pub pages: usize,
}

/// One example: an episode and the step that shows the failure.
struct Example {
    episode: usize,
    step: i32,
}

struct Group {
    kind: &'static str,
    name: String,
    examples: Vec<Example>,
}

/// Renders the camera frame at the end of a step that the recording has no
/// later frame of (the CLI passes the simulation's replay).
pub type RenderAfter = dyn Fn(&Episode, u32) -> std::result::Result<Image, String> + Sync;

/// The directory of the pages, inside the report directory.
pub const PAGES_DIR: &str = "episodes";

/// Writes the episode pages and their index under `dir/episodes/`, and
/// returns what `report.html` links to and shows.
pub fn write_pages(
    ds: &Dataset,
    dir: &Path,
    opts: &PagesOptions,
    render_after: Option<&RenderAfter>,
) -> Result<HtmlExtras> {
    let refs = ds.episode_refs()?;
    let index: BTreeMap<(&str, &str), usize> = refs
        .iter()
        .enumerate()
        .map(|(i, r)| ((r.run.as_str(), r.episode_id.as_str()), i))
        .collect();
    let by_label = ds.label_first_steps(|run, id| index.get(&(run, id)).copied())?;
    let groups = choose_examples(&refs, by_label, opts);

    let mut chosen: BTreeSet<usize> = groups
        .iter()
        .flat_map(|g| g.examples.iter().map(|e| e.episode))
        .collect();
    match opts.selection {
        Selection::All => chosen.extend(0..refs.len()),
        Selection::Failed => {
            chosen.extend((0..refs.len()).filter(|&i| refs[i].success == Some(false)))
        }
        Selection::Examples => {}
    }
    let chosen: Vec<usize> = chosen.into_iter().collect();
    // The labels of the pages' episodes only.
    let keys: Vec<(&str, &str)> = chosen
        .iter()
        .map(|&i| (refs[i].run.as_str(), refs[i].episode_id.as_str()))
        .collect();
    let labels = ds.labelled_steps(Some(&keys))?;
    let roots: BTreeMap<String, PathBuf> = ds
        .manifest
        .runs
        .iter()
        .filter_map(|r| Some((r.name.clone(), r.root.clone()?)))
        .collect();
    let base = ds.path.parent().map(Path::to_path_buf).unwrap_or_default();
    let files: Vec<PathBuf> = chosen
        .iter()
        .map(|&i| resolve(&refs[i].file, roots.get(&refs[i].run), &base))
        .collect();
    let episodes: Vec<std::result::Result<Episode, String>> =
        cleartrace_record::parallel::map(&files, opts.jobs, |f| {
            cleartrace_record::read_episode(f).map_err(|e| e.to_string())
        });
    let read: BTreeMap<usize, &std::result::Result<Episode, String>> =
        chosen.iter().copied().zip(episodes.iter()).collect();
    let paths: BTreeMap<usize, &PathBuf> = chosen.iter().copied().zip(files.iter()).collect();

    let pages_dir = dir.join(PAGES_DIR);
    fs::create_dir_all(&pages_dir).map_err(|e| AnalyzeError::io(&pages_dir, e))?;
    let mut hrefs: BTreeMap<usize, String> = BTreeMap::new();
    for (&i, ep) in &read {
        let r = &refs[i];
        let rel = page_path(r);
        let path = pages_dir.join(&rel);
        if let Some(parent) = path.parent() {
            fs::create_dir_all(parent).map_err(|e| AnalyzeError::io(parent, e))?;
        }
        let no_labels = BTreeMap::new();
        let step_labels = labels
            .get(&(r.run.clone(), r.episode_id.clone()))
            .unwrap_or(&no_labels);
        let html = episode_page(r, paths[&i], ep.as_ref(), step_labels);
        fs::write(&path, html).map_err(|e| AnalyzeError::io(&path, e))?;
        hrefs.insert(i, format!("{PAGES_DIR}/{rel}"));
    }
    let index = pages_dir.join("index.html");
    fs::write(&index, index_page(&refs, &hrefs)).map_err(|e| AnalyzeError::io(&index, e))?;

    // Frames after a last step, which no recording holds: re-simulated.
    let wanted: Vec<(usize, i32)> = groups
        .iter()
        .flat_map(|g| g.examples.iter())
        .filter(|e| matches!(read.get(&e.episode), Some(Ok(ep)) if !ep.steps.iter().any(|s| s.step() as i32 == e.step + 1)))
        .map(|e| (e.episode, e.step))
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let rendered: BTreeMap<(usize, i32), std::result::Result<Image, String>> = match render_after {
        Some(render) => {
            let frames = cleartrace_record::parallel::map(&wanted, opts.jobs, |&(i, step)| {
                match read.get(&i) {
                    Some(Ok(ep)) => render(ep, step.max(0) as u32),
                    _ => Err("the recording cannot be read".into()),
                }
            });
            wanted.iter().copied().zip(frames).collect()
        }
        None => BTreeMap::new(),
    };
    let mut table1_links = BTreeMap::new();
    for r in &refs {
        table1_links
            .entry((r.target.clone(), r.level, r.method.clone()))
            .or_insert_with(|| format!("{PAGES_DIR}/index.html#{}", cell_anchor(r)));
    }
    Ok(HtmlExtras {
        table1_links,
        examples_html: examples_section(&refs, &groups, &read, &hrefs, &rendered),
        pages: hrefs.len(),
    })
}

/// A recording: in its run directory as exported, else as named from the
/// current directory, else beside the dataset.
fn resolve(file: &str, root: Option<&PathBuf>, base: &Path) -> PathBuf {
    let p = PathBuf::from(file);
    let candidates = [
        root.map(|r| r.join(&p)),
        Some(p.clone()),
        Some(base.join(&p)),
    ];
    candidates
        .into_iter()
        .flatten()
        .find(|c| c.exists())
        .unwrap_or_else(|| root.map_or(p.clone(), |r| r.join(&p)))
}

/// `RUN/EPISODE.html`, both made safe as file names.
fn page_path(r: &EpisodeRef) -> String {
    format!(
        "{}/{}.html",
        partition_name(&r.run),
        partition_name(&r.episode_id)
    )
}

fn cell_anchor(r: &EpisodeRef) -> String {
    partition_name(&format!("cell-{}-L{}-{}", r.target, r.level, r.method))
}

/// Up to `per_group` episodes for every root cause (the first failed step,
/// or the last step when none failed before it) and every step-error label
/// (the labelled step), in an order fixed by the seed. Within a group the
/// examples are taken in turn from each (method, level) stratum, and no
/// episode is an example twice in the report, except as the one example of
/// a group whose every episode is already shown.
fn choose_examples(
    refs: &[EpisodeRef],
    by_label: BTreeMap<String, Vec<(usize, i32)>>,
    opts: &PagesOptions,
) -> Vec<Group> {
    // The seeded order of the episodes, each hashed once.
    let order: Vec<String> = refs
        .iter()
        .map(|r| sha256_hex(format!("{}/{}/{}", opts.seed, r.run, r.episode_id).as_bytes()))
        .collect();
    let mut used: BTreeSet<usize> = BTreeSet::new();
    let mut pick = |mut candidates: Vec<(usize, i32)>| -> Vec<Example> {
        candidates.sort_unstable_by(|a, b| (&order[a.0], a.1).cmp(&(&order[b.0], b.1)));
        candidates.dedup_by_key(|c| c.0);
        // No episode twice, unless the group would otherwise show none.
        let first = candidates.first().copied();
        candidates.retain(|c| !used.contains(&c.0));
        if candidates.is_empty() {
            candidates.extend(first);
        }
        // Strata in a fixed order; one from each in turn: (method, level,
        // root cause) to (episode, step) candidates.
        type Strata =
            BTreeMap<(String, i32, Option<String>), std::collections::VecDeque<(usize, i32)>>;
        let mut strata: Strata = BTreeMap::new();
        for c in candidates {
            let r = &refs[c.0];
            strata
                .entry((r.method.clone(), r.level, r.root_cause_detail.clone()))
                .or_default()
                .push_back(c);
        }
        let mut out = Vec::new();
        while out.len() < opts.per_group && strata.values().any(|q| !q.is_empty()) {
            for q in strata.values_mut() {
                if out.len() >= opts.per_group {
                    break;
                }
                if let Some((episode, step)) = q.pop_front() {
                    out.push(Example { episode, step });
                }
            }
        }
        used.extend(out.iter().map(|e| e.episode));
        out
    };
    let mut by_cause: BTreeMap<String, Vec<(usize, i32)>> = BTreeMap::new();
    for (i, r) in refs
        .iter()
        .enumerate()
        .filter(|(_, r)| r.success == Some(false))
    {
        let cause = r
            .root_cause
            .clone()
            .unwrap_or_else(|| "unclassified".into());
        let last = (r.steps - 1).max(0);
        let step = r.first_failure_step.filter(|&s| s <= last).unwrap_or(last);
        by_cause.entry(cause).or_default().push((i, step));
    }
    let mut causes: Vec<String> = by_cause.keys().cloned().collect();
    causes.sort_by_key(|c| {
        (
            ROOT_CAUSES
                .iter()
                .position(|k| k == c)
                .unwrap_or(usize::MAX),
            c.clone(),
        )
    });
    let mut groups: Vec<Group> = causes
        .into_iter()
        .map(|c| Group {
            kind: "root cause",
            examples: pick(by_cause.remove(&c).unwrap_or_default()),
            name: c,
        })
        .collect();
    groups.extend(by_label.into_iter().map(|(name, c)| Group {
        kind: "step error",
        name,
        examples: pick(c),
    }));
    groups.retain(|g| !g.examples.is_empty());
    groups
}

fn data_uri(image: &Image) -> Option<String> {
    if image.data.is_empty() {
        return None;
    }
    let mime = match image.format {
        ImageFormat::Jpeg => "image/jpeg",
        _ => "image/png",
    };
    Some(format!(
        "data:{mime};base64,{}",
        base64::engine::general_purpose::STANDARD.encode(&image.data)
    ))
}

fn frame(image: Option<&Image>, alt: &str, missing: &str) -> String {
    match image.and_then(|i| data_uri(i).map(|u| (i, u))) {
        Some((i, uri)) => format!(
            "<img src=\"{uri}\" width=\"{}\" height=\"{}\" alt=\"{}\">",
            i.width,
            i.height,
            escape(alt)
        ),
        None => format!("<div class=\"noframe\">{}</div>", escape(missing)),
    }
}

/// The knock-out bound the recording was made with (the simulation's
/// `sim.table_region_half_m` in the header's settings); `None` when the
/// recording does not say.
pub(crate) fn bound_m(ep: &Episode) -> Option<f64> {
    ep.header
        .planner
        .settings
        .get("sim.table_region_half_m")
        .or_else(|| ep.header.settings.get("sim.table_region_half_m"))
        .and_then(|v| v.parse::<f64>().ok())
        .filter(|v| v.is_finite() && *v > 0.0)
}

/// A world point in the image of `cam` (pixels; the camera frame is x
/// right, y down, z forward), `None` behind the camera.
pub(crate) fn project(cam: &cleartrace_schemas::CameraInfo, p: [f64; 3]) -> Option<[f64; 2]> {
    let t = cam.world_from_camera.translation_m;
    let [qx, qy, qz, qw] = cam.world_from_camera.rotation_xyzw;
    let d = [p[0] - t[0], p[1] - t[1], p[2] - t[2]];
    // The inverse rotation (conjugate quaternion) applied to d.
    let (x, y, z, w) = (-qx, -qy, -qz, qw);
    let u = [
        y * d[2] - z * d[1],
        z * d[0] - x * d[2],
        x * d[1] - y * d[0],
    ];
    let uu = [
        y * u[2] - z * u[1],
        z * u[0] - x * u[2],
        x * u[1] - y * u[0],
    ];
    let c = [
        d[0] + 2.0 * (w * u[0] + uu[0]),
        d[1] + 2.0 * (w * u[1] + uu[1]),
        d[2] + 2.0 * (w * u[2] + uu[2]),
    ];
    (c[2] > 1e-6).then(|| [cam.fx * c[0] / c[2] + cam.cx, cam.fy * c[1] / c[2] + cam.cy])
}

/// A step's frame with, drawn over it from the recorded camera, the
/// knock-out bound on the table (dashed) and the target (a ring): what a
/// caption saying "left the workspace" is read against. Without camera
/// intrinsics (absent), the frame alone.
fn marked_frame(s: &StepRecord, bound: Option<f64>, alt: &str) -> String {
    let img = frame(Some(&s.image), alt, "no camera frame recorded");
    let cam = &s.observation.camera;
    if s.observation
        .is_absent(cleartrace_schemas::AbsentPart::Camera)
        || cam.width == 0
        || cam.height == 0
        || cam.fx <= 0.0
        || !img.starts_with("<img")
    {
        return img;
    }
    let mut marks = String::new();
    if let Some(b) = bound {
        let corners = [[-b, -b], [b, -b], [b, b], [-b, b]];
        let pts: Option<Vec<[f64; 2]>> = corners
            .iter()
            .map(|c| project(cam, [c[0], c[1], 0.0]))
            .collect();
        if let Some(pts) = pts {
            let points: Vec<String> = pts
                .iter()
                .map(|p| format!("{:.1},{:.1}", p[0], p[1]))
                .collect();
            let _ = write!(
                marks,
                "<polygon class=\"bound\" points=\"{}\"><title>knock-out bound: {:.2} m either side of the workspace centre</title></polygon>",
                points.join(" "),
                b
            );
        }
    }
    if let Some(t) = s
        .observation
        .objects
        .iter()
        .find(|o| o.role == cleartrace_schemas::ObjectRole::Target)
    {
        if let Some(p) = project(cam, t.world_from_object.translation_m) {
            let _ = write!(
                marks,
                "<circle class=\"target\" cx=\"{:.1}\" cy=\"{:.1}\" r=\"{:.1}\"><title>target: {}</title></circle>",
                p[0],
                p[1],
                (cam.width as f64 / 24.0).max(3.0),
                escape(&t.name)
            );
        }
    }
    if marks.is_empty() {
        return img;
    }
    format!(
        "<div class=\"marked\">{img}<svg class=\"marks\" viewBox=\"0 0 {} {}\" preserveAspectRatio=\"none\" aria-hidden=\"true\">{marks}</svg></div>",
        cam.width, cam.height
    )
}

/// A recorded text as shown: a length that rounded to zero is written
/// "0 mm", not "-0 mm" (the recording keeps its text).
fn shown(text: String) -> String {
    text.replace("(-0 mm", "(0 mm").replace(" -0 mm", " 0 mm")
}

fn action_text(s: &StepRecord) -> String {
    let a = &s.action;
    let what = a.display();
    shown(if a.reason.is_empty() {
        what
    } else {
        format!("{what} | {}", a.reason)
    })
}

fn feedback_text(s: &StepRecord) -> String {
    let f = &s.outcome.feedback;
    let head = if f.success {
        "ok".to_string()
    } else {
        f.error
            .map(|e| e.as_str().to_string())
            .unwrap_or_else(|| "failed".into())
    };
    if f.message.is_empty() {
        head
    } else {
        shown(format!("{head}: {}", f.message))
    }
}

/// What the recording says left the workspace in a step (the outcome's
/// `knocked_out`, checked by the simulation against the workspace bound),
/// beside the skill's own message, which may say otherwise.
fn left_text(s: &StepRecord) -> Option<String> {
    (!s.outcome.knocked_out.is_empty())
        .then(|| format!("left the workspace: {}", s.outcome.knocked_out.join(", ")))
}

/// The CSS class of an outcome: `ok`, `fail`, or none when unknown.
fn success_class(s: Option<bool>) -> &'static str {
    match s {
        Some(true) => "ok",
        Some(false) => "fail",
        None => "",
    }
}

fn outcome_text(r: &EpisodeRef) -> String {
    match r.success {
        Some(true) => return "succeeded".into(),
        None => return "success unknown: no rule told (proxy mcp --success-tool)".into(),
        Some(false) => {}
    }
    let cause = r.root_cause.as_deref().unwrap_or("unclassified");
    match &r.root_cause_detail {
        Some(d) if !d.is_empty() => format!("failed: {cause} ({d})"),
        _ => format!("failed: {cause}"),
    }
}

const CSS: &str = "body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:13px}
th,td{border:1px solid #ccc;padding:3px 6px;text-align:left;vertical-align:top}
.strip{display:flex;flex-wrap:wrap;gap:12px}
figure{margin:0;width:260px;font-size:12px}
figure img,.noframe{width:256px;height:auto;image-rendering:pixelated;border:1px solid #ccc}
.noframe{height:120px;display:flex;align-items:center;justify-content:center;color:#777;background:#f6f6f6;text-align:center}
.fail{color:#b00}
.ok{color:#070}
.label{display:inline-block;background:#fde2e1;border-radius:3px;padding:0 4px;margin:1px}
.pair{display:flex;gap:8px;align-items:flex-start}
.marked{position:relative;width:256px}
.marked svg.marks{position:absolute;left:0;top:0;width:100%;height:100%;margin:0;pointer-events:none}
.marks .bound{fill:none;stroke:#ffd400;stroke-width:0.8;stroke-dasharray:3 2}
.marks .target{fill:none;stroke:#00e0ff;stroke-width:1}
.exchange pre{white-space:pre-wrap;word-break:break-word;max-height:20em;overflow:auto;background:#f6f6f6;padding:4px;font-size:11px}
.note{color:#555;font-size:14px}
svg{display:block;margin:0.5em 0}
svg text{font-family:system-ui,sans-serif}
";

fn head(title: &str) -> String {
    format!(
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{}</title>\n<style>\n{CSS}</style>\n</head>\n<body>\n",
        escape(title)
    )
}

/// One episode's page.
fn episode_page(
    r: &EpisodeRef,
    file: &Path,
    ep: std::result::Result<&Episode, &String>,
    labels: &BTreeMap<i32, Vec<String>>,
) -> String {
    let mut out = head(&format!("episode {}", r.episode_id));
    out.push_str("<p><a href=\"../../report.html\">report</a> · <a href=\"../index.html\">all episodes</a></p>\n");
    let _ = writeln!(out, "<h1>{}</h1>", escape(&r.episode_id));
    let class = success_class(r.success);
    let _ = writeln!(
        out,
        "<table>\n<tr><th>run</th><td>{}</td></tr>\n<tr><th>method</th><td>{}</td></tr>\n<tr><th>target, level</th><td>{}, {}</td></tr>\n<tr><th>scene</th><td>{}</td></tr>\n<tr><th>outcome</th><td class=\"{class}\">{}</td></tr>\n<tr><th>steps</th><td>{}</td></tr>\n<tr><th>recording</th><td><code>{}</code></td></tr>\n</table>",
        escape(&r.run),
        escape(&r.method),
        escape(&crate::render::target_label(&r.target)),
        escape(&crate::render::level_label(r.level)),
        escape(&r.scene),
        escape(&outcome_text(r)),
        r.steps,
        escape(&file.display().to_string())
    );
    let ep = match ep {
        Ok(ep) => ep,
        Err(e) => {
            let _ = writeln!(
                out,
                "<p class=\"fail\">The recording cannot be read: {}. This page shows only what the dataset holds.</p>\n</body>\n</html>",
                escape(e)
            );
            return out;
        }
    };
    if let Some(o) = &ep.outcome {
        let _ = writeln!(
            out,
            "<p>Termination: {} after {} steps, {:.1} s of episode time: {}</p>",
            escape(
                &serde_json::to_value(o.termination)
                    .ok()
                    .and_then(|v| v.as_str().map(String::from))
                    .unwrap_or_default()
            ),
            o.steps,
            o.episode_time_s,
            escape(&o.message)
        );
    }
    let _ = writeln!(
        out,
        "<p class=\"note\">To play the recording back with the camera, the 3D scene, the log and the trajectory plots, open <code>{}</code> in Foxglove and import the layout <code>docs/foxglove-layout.json</code> (Layouts, Import from file); set the layout variable <code>target</code> to <code>{}</code>.</p>",
        escape(&file.display().to_string()),
        escape(&r.target)
    );
    out.push_str("<h2>Over the episode</h2>\n");
    for plot in trajectory_plots(ep) {
        out.push_str(&plot);
        out.push('\n');
    }
    out.push_str("<h2>Steps</h2>\n<div class=\"strip\">\n");
    for s in &ep.steps {
        let k = s.step() as i32;
        let _ = write!(
            out,
            "<figure id=\"step-{k}\">{}<figcaption><b>step {k}</b>: {}<br>feedback: <span class=\"{}\">{}</span>",
            marked_frame(s, bound_m(ep), &format!("camera frame at step {k}")),
            escape(&action_text(s)),
            if s.outcome.feedback.success { "ok" } else { "fail" },
            escape(&feedback_text(s))
        );
        if let Some(left) = left_text(s) {
            let _ = write!(
                out,
                "<br><span class=\"fail left\">{}</span>",
                escape(&left)
            );
        }
        for l in labels.get(&k).into_iter().flatten() {
            let _ = write!(out, " <span class=\"label\">{}</span>", escape(l));
        }
        out.push_str(&exchange_details(s));
        out.push_str("</figcaption></figure>\n");
    }
    out.push_str("</div>\n</body>\n</html>\n");
    out
}

/// The prompt as sent and the reply as received, folded under a step's
/// frame; what the recording does not hold is said so.
fn exchange_details(s: &StepRecord) -> String {
    use cleartrace_schemas::{ChatRole, ContentPart};
    let mut prompt = String::new();
    for m in &s.prompt.messages {
        let role = match m.role {
            ChatRole::System => "system",
            ChatRole::User => "user",
            ChatRole::Assistant => "assistant",
            ChatRole::Tool => "tool",
        };
        let _ = writeln!(prompt, "[{role}]");
        for c in &m.content {
            match c {
                ContentPart::Text { text } => {
                    prompt.push_str(text);
                    prompt.push('\n');
                }
                ContentPart::ImageUrl { image_sha256, .. } => {
                    let _ = writeln!(
                        prompt,
                        "[image sha256 {}]",
                        image_sha256.get(..12).unwrap_or(image_sha256)
                    );
                }
            }
        }
    }
    if prompt.is_empty() {
        prompt = "no prompt recorded".into();
    }
    let mut reply = match &s.vlm.raw_reply {
        Some(r) => r.clone(),
        None => "no reply recorded".into(),
    };
    if let Some(r) = s.vlm.reasoning.as_deref().filter(|r| !r.is_empty()) {
        reply = format!("[reasoning]\n{r}\n[answer]\n{reply}");
    }
    format!(
        "<details class=\"exchange\"><summary>prompt and reply</summary><p>prompt (template {}):</p><pre>{}</pre><p>reply ({}):</p><pre>{}</pre></details>",
        escape(&s.prompt.template_version),
        escape(&prompt),
        escape(&serde_json::to_value(s.vlm.source).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default()),
        escape(&reply)
    )
}

fn named<'a>(it: impl Iterator<Item = (&'a str, [f64; 3])>) -> Vec<(&'a str, [f64; 3])> {
    it.collect()
}

/// An obstacle this far below where it started (m) has left the table: its
/// displacement is no distance on the table any more, and is drawn capped.
pub const OFF_TABLE_DROP_M: f64 = 0.05;
/// The cap of a displacement drawn for an object off the table (m).
const OFF_TABLE_CAP_M: f64 = 1.0;

/// Target height, finger contacts and obstacle displacement over the whole
/// episode (through the end of its last step), from the control-rate
/// samples and the 10 Hz obstacle poses, with a mark at each step's start
/// (its action) and where an object left the table.
fn trajectory_plots(ep: &Episode) -> Vec<String> {
    let base = ep
        .steps
        .first()
        .and_then(|s| s.trajectory.samples.first())
        .map(|s| s.world_from_target.translation_m[2]);
    let secs = |t: u64| t as f64 * 1e-9;
    let end_s = ep
        .steps
        .iter()
        .map(|s| secs(s.outcome.t_end_ns))
        .fold(0.0f64, f64::max);
    let mut marks: Vec<(f64, String)> = ep
        .steps
        .iter()
        .map(|s| {
            let name = s
                .action
                .kind()
                .map(|k| k.as_str().to_string())
                .unwrap_or_else(|| "rejected".into());
            (secs(s.observation.t_ns), format!("{} {name}", s.step()))
        })
        .collect();
    let mut height = Vec::new();
    let mut contacts = Vec::new();
    for s in &ep.steps {
        for x in &s.trajectory.samples {
            let t = secs(x.t_ns);
            height.push((
                t,
                x.world_from_target.translation_m[2] - base.unwrap_or(0.0),
            ));
            contacts.push((t, f64::from(x.finger_contacts)));
        }
    }
    let first: BTreeMap<&str, [f64; 3]> = ep
        .steps
        .first()
        .map(|s| {
            s.observation
                .objects
                .iter()
                .filter(|o| o.role == ObjectRole::Obstacle)
                .map(|o| (o.name.as_str(), o.world_from_object.translation_m))
                .collect()
        })
        .unwrap_or_default();
    // Every recorded obstacle pose in time order: the observation of each
    // step, its 10 Hz poses, and the poses after it.
    type Poses<'a> = Vec<(f64, Vec<(&'a str, [f64; 3])>)>;
    let mut poses: Poses<'_> = Vec::new();
    for s in &ep.steps {
        poses.push((
            secs(s.observation.t_ns),
            named(
                s.observation
                    .objects
                    .iter()
                    .map(|o| (o.name.as_str(), o.world_from_object.translation_m)),
            ),
        ));
        for x in s
            .trajectory
            .samples
            .iter()
            .filter(|x| !x.obstacle_poses.is_empty())
        {
            poses.push((
                secs(x.t_ns),
                named(
                    x.obstacle_poses
                        .iter()
                        .map(|o| (o.name.as_str(), o.world_from_object.translation_m)),
                ),
            ));
        }
        if !s.outcome.objects_after.is_empty() {
            poses.push((
                secs(s.outcome.t_end_ns),
                named(
                    s.outcome
                        .objects_after
                        .iter()
                        .map(|o| (o.name.as_str(), o.world_from_object.translation_m)),
                ),
            ));
        }
    }
    let mut off_table: BTreeSet<&str> = BTreeSet::new();
    let mut displacement: Vec<(f64, f64)> = Vec::new();
    for (t, objs) in &poses {
        let mut d = 0.0f64;
        for (name, b) in objs {
            let Some(a) = first.get(name) else { continue };
            if b[2] < a[2] - OFF_TABLE_DROP_M {
                if off_table.insert(name) {
                    marks.push((*t, format!("{name} off the table")));
                }
                d = d.max(OFF_TABLE_CAP_M);
                continue;
            }
            d = d.max(((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt());
        }
        displacement.push((*t, d));
    }
    let mut out = Vec::new();
    if !height.is_empty() {
        out.push(svg::line_plot(
            "Target height above its start (m)",
            "m",
            &height,
            end_s,
            &marks,
        ));
        out.push(svg::line_plot(
            "Finger contacts with the target",
            "contacts",
            &contacts,
            end_s,
            &marks,
        ));
    }
    if displacement.len() > 1 {
        let title = if off_table.is_empty() {
            "Largest obstacle displacement on the table (m)".to_string()
        } else {
            format!(
                "Largest obstacle displacement on the table (m; off the table, drawn at {OFF_TABLE_CAP_M} m: {})",
                off_table.iter().copied().collect::<Vec<_>>().join(", ")
            )
        };
        out.push(svg::line_plot(&title, "m", &displacement, end_s, &marks));
    }
    out
}

/// Above this many episodes the index lists only those with a page (and
/// counts the rest), so that it stays a page a browser opens.
pub const INDEX_MAX_ROWS: usize = 5000;

/// Every episode by Table I cell, with a link to its page when it has one.
fn index_page(refs: &[EpisodeRef], hrefs: &BTreeMap<usize, String>) -> String {
    let mut out = head("cleartrace episodes");
    out.push_str("<p><a href=\"../report.html\">report</a></p>\n<h1>Episodes by target, level and method</h1>\n");
    let all = refs.len() <= INDEX_MAX_ROWS;
    if !all {
        let _ = writeln!(
            out,
            "<p class=\"note\">{} episodes: each cell lists the episodes that have a page; the dataset's <code>episodes</code> table holds them all.</p>",
            refs.len()
        );
    }
    let mut cells: BTreeMap<(String, i32, String), Vec<usize>> = BTreeMap::new();
    for (i, r) in refs.iter().enumerate() {
        cells
            .entry((r.target.clone(), r.level, r.method.clone()))
            .or_default()
            .push(i);
    }
    for ((target, level, method), eps) in &cells {
        let ok = eps
            .iter()
            .filter(|&&i| refs[i].success == Some(true))
            .count();
        let _ = writeln!(
            out,
            "<h2 id=\"{}\">{} · {} · {}: {}/{} succeeded</h2>\n<table>\n<tr><th>episode</th><th>run</th><th>outcome</th><th>steps</th></tr>",
            cell_anchor(&refs[eps[0]]),
            escape(&crate::render::target_label(target)),
            escape(&crate::render::level_label(*level)),
            escape(method),
            ok,
            eps.len()
        );
        for &i in eps.iter().filter(|&&i| all || hrefs.contains_key(&i)) {
            let r = &refs[i];
            let name = match hrefs.get(&i) {
                Some(h) => format!(
                    "<a href=\"{}\">{}</a>",
                    escape(h.trim_start_matches(&format!("{PAGES_DIR}/"))),
                    escape(&r.episode_id)
                ),
                None => format!("{} <code>{}</code>", escape(&r.episode_id), escape(&r.file)),
            };
            let _ = writeln!(
                out,
                "<tr><td>{name}</td><td>{}</td><td class=\"{}\">{}</td><td>{}</td></tr>",
                escape(&r.run),
                success_class(r.success),
                escape(&outcome_text(r)),
                r.steps
            );
        }
        out.push_str("</table>\n");
    }
    out.push_str("</body>\n</html>\n");
    out
}

/// The report's "Failure examples": per group, the frame at the step and
/// the frame after it, side by side, linking to the episode's page.
fn examples_section(
    refs: &[EpisodeRef],
    groups: &[Group],
    read: &BTreeMap<usize, &std::result::Result<Episode, String>>,
    hrefs: &BTreeMap<usize, String>,
    rendered: &BTreeMap<(usize, i32), std::result::Result<Image, String>>,
) -> String {
    let mut out = String::from(
        "<section id=\"examples\">\n<h2>Failure examples</h2>\n<p class=\"note\">For every root cause and every step-error label, example episodes (chosen in a seeded order, the same for the same dataset, taken in turn from each method, level and detail, and no episode twice unless a group has no other): the camera frame at the step that shows the failure and the frame after it. Each links to the episode's page.</p>\n",
    );
    if groups.is_empty() {
        out.push_str("<p>No failed episode and no step error in this dataset.</p>\n");
    }
    for g in groups {
        let _ = writeln!(
            out,
            "<h3 id=\"example-{}\">{} <code>{}</code></h3>",
            partition_name(&g.name),
            g.kind,
            escape(&g.name)
        );
        for e in &g.examples {
            let r = &refs[e.episode];
            let link = hrefs
                .get(&e.episode)
                .map(|h| {
                    format!(
                        "<a href=\"{}\">{}</a>",
                        escape(&format!("{h}#step-{}", e.step)),
                        escape(&r.episode_id)
                    )
                })
                .unwrap_or_else(|| escape(&r.episode_id));
            let _ = write!(
                out,
                "<div class=\"example\"><p>{link}: {} · level {} · {}, step {} · {}</p>",
                escape(&r.target),
                r.level,
                escape(&r.method),
                e.step,
                escape(&outcome_text(r))
            );
            match read.get(&e.episode) {
                Some(Ok(ep)) => {
                    let at = ep.steps.iter().find(|s| s.step() as i32 == e.step);
                    let next = ep.steps.iter().find(|s| s.step() as i32 == e.step + 1);
                    let (after, note) = match (next, rendered.get(&(e.episode, e.step))) {
                        (Some(n), _) => (frame(Some(&n.image), "after", ""), String::new()),
                        (None, Some(Ok(img))) => (
                            frame(Some(img), "after", ""),
                            " (re-simulated: the recording ends with this step)".to_string(),
                        ),
                        (None, Some(Err(why))) => (
                            frame(
                                None,
                                "after",
                                &format!("no frame after the last step: {why}"),
                            ),
                            String::new(),
                        ),
                        (None, None) => (
                            frame(
                                None,
                                "after",
                                "the recording has no frame after its last step",
                            ),
                            String::new(),
                        ),
                    };
                    let _ = write!(
                        out,
                        "<div class=\"pair\"><figure>{}<figcaption>before step {}: {}</figcaption></figure><figure>{after}<figcaption>{}{}</figcaption></figure></div>",
                        frame(at.map(|s| &s.image), "before", "no frame recorded"),
                        e.step,
                        escape(&at.map(action_text).unwrap_or_default()),
                        escape(&at.map(|s| match left_text(s) {
                            Some(left) => format!("after: {}; {left}", feedback_text(s)),
                            None => format!("after: {}", feedback_text(s)),
                        }).unwrap_or_default()),
                        escape(&note)
                    );
                }
                Some(Err(err)) => {
                    let _ = write!(
                        out,
                        "<p class=\"fail\">The recording cannot be read: {}</p>",
                        escape(err)
                    );
                }
                None => {}
            }
            out.push_str("</div>\n");
        }
    }
    out.push_str("</section>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The front camera looks at the workspace centre, 3 cm above the table
    /// (sim/src/camera.rs): projected with the recorded camera, that point
    /// is the image centre, and every step's target is inside the image.
    #[test]
    fn the_recorded_camera_projects_the_workspace_centre_to_the_image_centre() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../fixtures/episodes/00-mug-l2-00-full.mcap");
        let ep = cleartrace_record::read_episode(&path).unwrap();
        for s in &ep.steps {
            let cam = &s.observation.camera;
            let c = project(cam, [0.0, 0.0, 0.03]).unwrap();
            assert!(
                (c[0] - cam.cx).abs() < 0.5 && (c[1] - cam.cy).abs() < 0.5,
                "{c:?} vs ({}, {})",
                cam.cx,
                cam.cy
            );
            let t = s
                .observation
                .objects
                .iter()
                .find(|o| o.role == cleartrace_schemas::ObjectRole::Target)
                .unwrap();
            let p = project(cam, t.world_from_object.translation_m).unwrap();
            assert!(
                (0.0..cam.width as f64).contains(&p[0]) && (0.0..cam.height as f64).contains(&p[1]),
                "{p:?}"
            );
            // A point behind the camera has no image.
            let behind = cam.world_from_camera.translation_m;
            assert!(project(cam, [behind[0] + 1.0, behind[1], behind[2] + 0.5]).is_none());
        }
    }

    /// Every caption that says an object left the workspace (`knocked_out`
    /// of the step) is read against the poses after that step: the object
    /// is outside the bound drawn on the frame, or below the table top.
    #[test]
    fn every_left_the_workspace_caption_agrees_with_the_poses_after_its_step() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/episodes");
        let mut checked = 0;
        for f in std::fs::read_dir(&dir).unwrap() {
            let ep = cleartrace_record::read_episode(f.unwrap().path()).unwrap();
            let bound = bound_m(&ep).unwrap_or(0.25);
            for (i, s) in ep.steps.iter().enumerate() {
                if left_text(s).is_none() {
                    continue;
                }
                let after: Vec<(&str, [f64; 3])> = if s.outcome.objects_after.is_empty() {
                    let next = &ep.steps[i + 1].observation.objects;
                    next.iter()
                        .map(|o| (o.name.as_str(), o.world_from_object.translation_m))
                        .collect()
                } else {
                    s.outcome
                        .objects_after
                        .iter()
                        .map(|o| (o.name.as_str(), o.world_from_object.translation_m))
                        .collect()
                };
                for name in &s.outcome.knocked_out {
                    let p = after
                        .iter()
                        .find(|(n, _)| n == name)
                        .map(|(_, p)| *p)
                        .unwrap_or_else(|| {
                            panic!("{}: {name} has no pose after step {i}", ep.path.display())
                        });
                    assert!(
                        p[0].abs() > bound || p[1].abs() > bound || p[2] < -0.01,
                        "{}: step {i} says {name} left the workspace, but it is at {p:?} (bound {bound} m)",
                        ep.path.display()
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked > 0, "the golden episodes have knock-outs to check");
    }
}
