//! The report's episode pages, failure examples and Foxglove layout:
//! `analyze report` on the golden episodes, pages checked for structure,
//! links and chart ticks, opened in headless Chromium (the system package,
//! driven by puppeteer-core), and `docs/foxglove-layout.json` checked
//! against a golden recording.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::{cleartrace, p, root, text};

/// `analyze report` straight from the golden run directory.
fn golden_report(dir: &Path, extra: &[&str]) -> PathBuf {
    let report = dir.join("report");
    let mut args = vec!["analyze", "report", "fixtures/episodes", "-o", p(&report)];
    args.extend_from_slice(extra);
    let o = cleartrace(&args);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    report
}

fn pages(report: &Path) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(report.join("episodes/episodes"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    out.sort();
    out
}

/// The texts of the elements with `class="CLASS"` in one SVG.
fn texts_of(svg: &str, class: &str) -> Vec<String> {
    let marker = format!("class=\"{class}\"");
    svg.split("<text ")
        .filter(|t| t.starts_with(&marker))
        .filter_map(|t| Some(t.split_once('>')?.1.split_once("</text>")?.0.to_string()))
        .collect()
}

/// The (position, label) of the ticks with `class="CLASS"`: the `x`
/// attribute for `tick-x`, the `y` one for `tick-y`.
fn ticks_at(svg: &str, class: &str) -> Vec<(f64, String)> {
    let marker = format!("class=\"{class}\"");
    let attr = if class == "tick-x" { " x=\"" } else { " y=\"" };
    svg.split("<text ")
        .filter(|t| t.starts_with(&marker))
        .filter_map(|t| {
            let (tag, rest) = t.split_once('>')?;
            let pos = tag.split(attr).nth(1)?.split('"').next()?.parse().ok()?;
            Some((pos, rest.split_once("</text>")?.0.to_string()))
        })
        .collect()
}

/// Every numeric axis is linear: the labels' values are an affine function
/// of their positions (labels 0, 2, 4, 5, 7 at evenly spaced ticks fail).
fn assert_ticks_at_their_values(svg: &str, what: &str) {
    for class in ["tick-x", "tick-y"] {
        let ticks: Vec<(f64, f64)> = ticks_at(svg, class)
            .into_iter()
            .filter_map(|(p, l)| Some((p, l.parse::<f64>().ok()?)))
            .collect();
        if ticks.len() < 3 {
            continue;
        }
        let (p0, v0) = ticks[0];
        let (p1, v1) = ticks[ticks.len() - 1];
        let per = (p1 - p0) / (v1 - v0);
        for &(p, v) in &ticks {
            let want = p0 + (v - v0) * per;
            assert!(
                (p - want).abs() <= 0.6,
                "{what}: {class} label {v} is drawn at {p:.1}, its value belongs at {want:.1}: {ticks:?}"
            );
        }
    }
}

fn assert_ticks_distinct(html: &str, what: &str) {
    let mut charts = 0;
    for svg in html.split("<svg").skip(1) {
        let svg = svg.split("</svg>").next().unwrap();
        charts += 1;
        assert_ticks_at_their_values(svg, what);
        for class in ["tick-y", "tick-x"] {
            let ticks = texts_of(svg, class);
            let distinct: BTreeSet<&String> = ticks.iter().collect();
            assert_eq!(
                distinct.len(),
                ticks.len(),
                "{what}: a chart repeats a tick label on its {class} axis: {ticks:?}"
            );
        }
    }
    assert!(charts > 0, "{what}: no charts");
}

#[test]
fn the_report_links_to_episode_pages_with_filmstrips_and_examples() {
    let dir = tempfile::tempdir().unwrap();
    let report = golden_report(dir.path(), &["--episodes", "all"]);
    let html = std::fs::read_to_string(report.join("report.html")).unwrap();

    // Every golden episode has a page, with one frame per step.
    let pages = pages(&report);
    assert_eq!(pages.len(), 34);
    let page =
        std::fs::read_to_string(report.join("episodes/episodes/golden_01-mug-l2-04-full.html"))
            .unwrap();
    assert!(page.contains("<h1>golden/01-mug-l2-04-full</h1>"));
    assert_eq!(page.matches("<img src=\"data:image/png;base64,").count(), 3);
    assert!(page.contains("feedback: <span class=\"fail\">knocked_out"));
    assert!(page.contains("Target height above its start (m)"));
    assert!(page.contains("docs/foxglove-layout.json"));
    assert_ticks_distinct(&page, "episode page");

    // Table I cells link to their episodes; every link resolves.
    assert!(html.contains("<td><a href=\"episodes/index.html#cell-apple-L3-full\">"));
    let index = std::fs::read_to_string(report.join("episodes/index.html")).unwrap();
    assert!(index.contains("id=\"cell-apple-L3-full\""));
    for href in html
        .split("href=\"")
        .skip(1)
        .map(|h| h.split('"').next().unwrap())
        .filter(|h| !h.starts_with('#'))
    {
        let file = href.split('#').next().unwrap();
        assert!(report.join(file).is_file(), "dangling link {href}");
    }

    // Examples for every root cause and step-error label in the dataset,
    // with the frames before and after; a last step's after frame is
    // re-simulated and says so.
    for cause in ["obstacle_knocked_out", "grasp_miss", "lift_failure"] {
        assert!(
            html.contains(&format!("id=\"example-{cause}\"")),
            "no examples of {cause}"
        );
    }
    assert!(html.contains("id=\"example-knocked_out\""));
    assert!(html.contains("(re-simulated: the recording ends with this step)"));
    assert!(!html.contains("the simulation no longer reproduces"));
    assert_ticks_distinct(&html, "report.html");
    // The latency chart is labelled in a unit that fits the heuristic's
    // sub-millisecond calls.
    assert!(
        html.contains("Planner latency per call (µs)"),
        "latency unit"
    );

    // The choice of examples is fixed by the seed.
    let again = golden_report(&dir.path().join("again"), &["--episodes", "all"]);
    let examples = |h: &str| {
        h.split("<section id=\"examples\">")
            .nth(1)
            .unwrap()
            .to_string()
    };
    assert_eq!(
        examples(&html),
        examples(&std::fs::read_to_string(again.join("report.html")).unwrap())
    );
}

/// The element skeleton of a page: tags with their id and class, no text.
fn skeleton(html: &str) -> String {
    let mut out = String::new();
    for tag in html.split('<').skip(1) {
        let tag = tag.split('>').next().unwrap();
        if tag.starts_with('!') || tag.starts_with('/') {
            continue;
        }
        let name = tag.split_whitespace().next().unwrap_or("");
        if ["svg", "line", "text", "path", "rect"].contains(&name) {
            continue;
        }
        let attr = |a: &str| {
            tag.split(&format!("{a}=\""))
                .nth(1)
                .map(|v| format!(" {a}={}", v.split('"').next().unwrap()))
                .unwrap_or_default()
        };
        out.push_str(&format!("{name}{}{}\n", attr("id"), attr("class")));
    }
    out
}

#[test]
fn an_episode_page_keeps_its_structure() {
    let dir = tempfile::tempdir().unwrap();
    let report = golden_report(dir.path(), &["--episodes", "all"]);
    let page =
        std::fs::read_to_string(report.join("episodes/episodes/golden_11-mug-l3-05-full.html"))
            .unwrap();
    let got = skeleton(&page);
    insta::with_settings!({
        prepend_module_to_snapshot => false,
        omit_expression => true,
    }, {
        insta::assert_snapshot!("episode-page", got);
    });
}

#[test]
fn a_page_whose_recording_is_gone_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    for f in ["00-mug-l2-00-full.mcap", "00-pear-l3-00-full.mcap"] {
        std::fs::copy(root().join("fixtures/episodes").join(f), run.join(f)).unwrap();
    }
    let ds = dir.path().join("dataset");
    let o = cleartrace(&["analyze", "export", p(&run), "-o", p(&ds)]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    std::fs::remove_file(run.join("00-pear-l3-00-full.mcap")).unwrap();
    let report = dir.path().join("report");
    let o = cleartrace(&[
        "analyze",
        "report",
        p(&ds),
        "-o",
        p(&report),
        "--episodes",
        "all",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let page = std::fs::read_to_string(report.join("episodes/run/golden_00-pear-l3-00-full.html"))
        .unwrap();
    assert!(page.contains("The recording cannot be read"), "{page}");
    assert!(page.contains("00-pear-l3-00-full.mcap"));
}

#[test]
fn the_report_and_a_page_load_in_headless_chromium() {
    if std::env::var_os("CLEARTRACE_SKIP_BROWSER").is_some() {
        return;
    }
    let chromium = ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .map(|c| {
            Command::new("sh")
                .args(["-c", &format!("command -v {c}")])
                .output()
        })
        .filter_map(|o| o.ok().filter(|o| o.status.success()))
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .next()
        .expect(
            "no Chromium on PATH: `scripts/test` installs it (apt-get install chromium); \
             set CLEARTRACE_SKIP_BROWSER=1 to skip this test",
        );
    let dir = tempfile::tempdir().unwrap();
    let report = golden_report(dir.path(), &["--episodes", "all"]);
    // Screenshots stay under the build directory, as CI artifacts.
    let shots = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("report-screenshots");
    std::fs::create_dir_all(&shots).unwrap();
    let page = report.join("episodes/episodes/golden_00-apple-l3-00-full.html");
    let o = Command::new("node")
        .arg(root().join("interop/check_report.mjs"))
        .arg(&chromium)
        .arg(&shots)
        .arg(report.join("report.html"))
        .arg(&page)
        .arg(report.join("episodes/index.html"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let seen: Vec<serde_json::Value> = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(seen.len(), 3);
    for s in &seen {
        for k in ["console_errors", "page_errors", "failed_requests"] {
            assert_eq!(s[k], serde_json::json!([]), "{k}: {s}");
        }
        assert_eq!(
            s["images"], s["images_decoded"],
            "an image did not decode: {s}"
        );
        assert!(Path::new(s["screenshot"].as_str().unwrap()).is_file());
        // Nothing scrolls the page sideways: wide tables scroll in their
        // own box, charts scale to the column.
        let widths = s["widths"].as_array().unwrap();
        assert_eq!(widths.len(), 2);
        for w in widths {
            let (scroll, client) = (
                w["scroll_width"].as_u64().unwrap(),
                w["client_width"].as_u64().unwrap(),
            );
            assert!(
                scroll <= client,
                "{} scrolls sideways at {} px: scroll width {scroll} > {client}",
                s["page"],
                w["width"]
            );
            assert!(Path::new(w["screenshot"].as_str().unwrap()).is_file());
        }
    }
    assert!(seen[0]["images"].as_u64().unwrap() >= 10, "{}", seen[0]);
    assert_eq!(seen[1]["images"], 1);
}

/// Every topic, frame and field that `docs/foxglove-layout.json` names
/// exists in a golden recording, and every panel is in the layout.
#[test]
fn the_foxglove_layout_names_only_what_a_recording_holds() {
    let layout: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root().join("docs/foxglove-layout.json")).unwrap(),
    )
    .unwrap();
    let bytes = std::fs::read(root().join("fixtures/episodes/11-mug-l3-05-full.mcap")).unwrap();
    let mut messages: BTreeMap<String, Vec<serde_json::Value>> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        // The trajectory is protobuf since format 1.2; its fields are named
        // as in the JSON trajectory, which is what the layout's paths read.
        let value = if m.channel.message_encoding == "protobuf" {
            serde_json::to_value(cleartrace_schemas::trajectory_pb::decode(&m.data).unwrap())
                .unwrap()
        } else {
            serde_json::from_slice(&m.data).unwrap()
        };
        messages
            .entry(m.channel.topic.clone())
            .or_default()
            .push(value);
    }
    let frames: BTreeSet<String> = messages["/tf"]
        .iter()
        .flat_map(|t| t["transforms"].as_array().unwrap().iter())
        .flat_map(|t| [t["child_frame_id"].clone(), t["parent_frame_id"].clone()])
        .map(|f| f.as_str().unwrap().to_string())
        .collect();
    let vars = &layout["globalVariables"];
    // A field path's first member exists in the topic's messages.
    let check_path = |path: &str| {
        let (topic, rest) = path.split_once('.').unwrap_or((path, ""));
        let msgs = messages
            .get(topic)
            .unwrap_or_else(|| panic!("{path}: no topic {topic} in the recording"));
        let field = rest
            .split(['.', '[', '{'])
            .next()
            .unwrap_or_default()
            .to_string();
        if !field.is_empty() {
            assert!(
                msgs.iter().any(|m| m.get(&field).is_some()),
                "{path}: {topic} has no field {field}"
            );
        }
        for filter in rest.split('{').skip(1) {
            let value = filter
                .split('}')
                .next()
                .unwrap()
                .split("==")
                .nth(1)
                .unwrap();
            let frame = match value.strip_prefix('$') {
                Some(var) => vars[var]
                    .as_str()
                    .unwrap_or_else(|| panic!("{path}: no global variable {var}"))
                    .to_string(),
                None => value.trim_matches('"').to_string(),
            };
            assert!(frames.contains(&frame), "{path}: no frame {frame} on /tf");
        }
    };
    let configs = layout["configById"].as_object().unwrap();
    let mut used = BTreeSet::new();
    fn leaves(v: &serde_json::Value, out: &mut BTreeSet<String>) {
        match v {
            serde_json::Value::String(s) => {
                out.insert(s.clone());
            }
            serde_json::Value::Object(m) => {
                for k in ["first", "second"] {
                    if let Some(c) = m.get(k) {
                        leaves(c, out);
                    }
                }
            }
            _ => {}
        }
    }
    leaves(&layout["layout"], &mut used);
    assert_eq!(
        used,
        configs.keys().cloned().collect::<BTreeSet<_>>(),
        "every panel is shown, every shown panel configured"
    );
    let mut kinds = BTreeSet::new();
    for (id, c) in configs {
        let kind = id.split('!').next().unwrap();
        kinds.insert(kind.to_string());
        match kind {
            "Image" => check_path(c["imageMode"]["imageTopic"].as_str().unwrap()),
            "3D" => {
                for t in c["topics"].as_object().unwrap().keys() {
                    check_path(t);
                }
                for f in c["transforms"].as_object().unwrap().keys() {
                    let f = f.strip_prefix("frame:").unwrap();
                    assert!(frames.contains(f), "3D: no frame {f} on /tf");
                }
                assert!(frames.contains(c["followTf"].as_str().unwrap()));
            }
            "RosOut" => check_path(c["topicToRender"].as_str().unwrap()),
            "Plot" => {
                for path in c["paths"].as_array().unwrap() {
                    check_path(path["value"].as_str().unwrap());
                }
            }
            other => panic!("unexpected panel {other}"),
        }
    }
    assert_eq!(
        kinds,
        ["3D", "Image", "Plot", "RosOut"]
            .iter()
            .map(|s| s.to_string())
            .collect::<BTreeSet<_>>()
    );
}
