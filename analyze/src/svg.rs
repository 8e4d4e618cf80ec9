//! Inline SVG charts for `report.html`: grouped bars with Wilson intervals,
//! stacked bars and step curves. Plain SVG 1.1, no scripts, no fonts to load.

use std::collections::BTreeSet;
use std::fmt::Write as _;

use crate::render::escape;
use crate::report::Report;

const PALETTE: [&str; 12] = [
    "#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#76b7b2", "#edc948", "#b07aa1", "#ff9da7",
    "#9c755f", "#bab0ac", "#86bcb6", "#d37295",
];

fn colour(i: usize) -> &'static str {
    PALETTE[i % PALETTE.len()]
}

/// A value with an optional interval.
type Bar = Option<(f64, Option<(f64, f64)>)>;

struct Frame {
    width: f64,
    height: f64,
    left: f64,
    right: f64,
    top: f64,
    bottom: f64,
}

impl Frame {
    fn plot_w(&self) -> f64 {
        self.width - self.left - self.right
    }
    fn plot_h(&self) -> f64 {
        self.height - self.top - self.bottom
    }
    fn y(&self, v: f64, max: f64) -> f64 {
        self.top + self.plot_h() * (1.0 - (v / max).clamp(0.0, 1.0))
    }
}

fn open(out: &mut String, f: &Frame, title: &str) {
    let _ = write!(
        out,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" role=\"img\" aria-label=\"{t}\">\
         <rect width=\"{w}\" height=\"{h}\" fill=\"#fff\"/>\
         <text x=\"{x}\" y=\"16\" font-size=\"13\" font-weight=\"bold\">{t}</text>",
        w = f.width,
        h = f.height,
        x = f.left,
        t = escape(title)
    );
}

/// The labels of `ticks + 1` evenly spaced ticks from 0 to `max`, with the
/// fewest decimals that tell every tick apart and that write each tick's
/// value exactly (a label never names another value than its position).
pub fn tick_labels(max: f64, ticks: u32) -> Vec<String> {
    let values: Vec<f64> = (0..=ticks)
        .map(|i| max * f64::from(i) / f64::from(ticks.max(1)))
        .collect();
    labels_of(&values)
}

/// Labels for tick values: the fewest decimals that write each value to
/// within a millionth of the largest, so that every label is the value at
/// its position.
pub fn labels_of(values: &[f64]) -> Vec<String> {
    let scale = values
        .iter()
        .fold(0.0f64, |m, v| m.max(v.abs()))
        .max(f64::MIN_POSITIVE);
    (0..=9)
        .map(|decimals| {
            values
                .iter()
                .map(|v| format!("{v:.decimals$}"))
                .collect::<Vec<_>>()
        })
        .find(|labels| {
            let distinct: BTreeSet<&String> = labels.iter().collect();
            distinct.len() == labels.len()
                && labels.iter().zip(values).all(|(l, v)| {
                    l.parse::<f64>()
                        .is_ok_and(|x| (x - v).abs() <= 1e-6 * scale)
                })
        })
        .unwrap_or_else(|| values.iter().map(|v| format!("{v:e}")).collect())
}

/// Round tick values 0, step, 2 step, ... up to the first at or beyond
/// `max`, the step 1, 2, 2.5 or 5 times a power of ten, at most `ticks`
/// intervals.
pub fn nice_ticks(max: f64, ticks: u32) -> Vec<f64> {
    let raw = (max / f64::from(ticks.max(1))).max(1e-12);
    let p = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|k| k * p)
        .find(|&v| v >= raw * (1.0 - 1e-9))
        .unwrap_or(10.0 * p);
    let n = ((max / step) * (1.0 - 1e-12)).ceil().max(1.0) as u32;
    (0..=n).map(|i| step * f64::from(i)).collect()
}

fn y_axis(out: &mut String, f: &Frame, max: f64, label: &str) {
    let ticks = 5;
    for (i, text) in tick_labels(max, ticks).iter().enumerate() {
        let v = max * i as f64 / f64::from(ticks);
        let y = f.y(v, max);
        let _ = write!(
            out,
            "<line x1=\"{l}\" x2=\"{r}\" y1=\"{y:.1}\" y2=\"{y:.1}\" stroke=\"#e5e5e5\"/>\
             <text class=\"tick-y\" x=\"{tx}\" y=\"{ty:.1}\" font-size=\"10\" text-anchor=\"end\">{text}</text>",
            l = f.left,
            r = f.left + f.plot_w(),
            tx = f.left - 4.0,
            ty = y + 3.0,
        );
    }
    let _ = write!(
        out,
        "<text x=\"12\" y=\"{y:.1}\" font-size=\"11\" transform=\"rotate(-90 12 {y:.1})\" text-anchor=\"middle\">{l}</text>",
        y = f.top + f.plot_h() / 2.0,
        l = escape(label)
    );
}

/// One legend entry: a swatch in series colour `i` and the name, baseline at `y`.
fn legend_item(out: &mut String, x: f64, y: f64, i: usize, name: &str) {
    let _ = write!(
        out,
        "<rect x=\"{x:.1}\" y=\"{ry:.1}\" width=\"10\" height=\"10\" fill=\"{c}\"/><text x=\"{tx:.1}\" y=\"{y:.1}\" font-size=\"11\">{n}</text>",
        ry = y - 9.0,
        c = colour(i),
        tx = x + 14.0,
        n = escape(name)
    );
}

/// The legend of the series in `shown` (indices into `names`, which keep
/// their colours): a series without a mark in the chart has no entry.
fn legend(out: &mut String, f: &Frame, names: &[String], shown: &[usize]) {
    let mut x = f.left;
    for &i in shown {
        let n = &names[i];
        legend_item(out, x, f.height - 10.0, i, n);
        x += 24.0 + 6.5 * n.len() as f64;
    }
}

/// Grouped bars: one group per `groups` entry, one bar per series, with
/// interval whiskers where given.
fn grouped_bars(
    title: &str,
    y_label: &str,
    groups: &[String],
    series: &[String],
    max: Option<f64>,
    value: impl Fn(usize, usize) -> Bar,
) -> String {
    let per_group = series.len().max(1) as f64;
    let width = (120.0 + groups.len() as f64 * (per_group * 18.0 + 24.0)).clamp(360.0, 1100.0);
    let long = groups.iter().map(|g| g.len()).max().unwrap_or(0) as f64;
    let f = Frame {
        width,
        height: 300.0 + 4.0 * long,
        left: 56.0,
        right: 12.0,
        top: 28.0,
        bottom: 58.0 + 4.0 * long,
    };
    let max = max.unwrap_or_else(|| {
        let m = (0..groups.len())
            .flat_map(|g| (0..series.len()).map(move |s| (g, s)))
            .filter_map(|(g, s)| value(g, s).map(|(v, i)| i.map_or(v, |i| i.1.max(v))))
            .fold(0.0f64, f64::max);
        nice_max(m)
    });
    let mut out = String::new();
    open(&mut out, &f, title);
    y_axis(&mut out, &f, max, y_label);
    let gw = f.plot_w() / groups.len().max(1) as f64;
    let bw = (gw * 0.8 / per_group).min(28.0);
    for (gi, g) in groups.iter().enumerate() {
        let gx = f.left + gw * gi as f64 + (gw - bw * per_group) / 2.0;
        for si in 0..series.len() {
            let Some((v, interval)) = value(gi, si) else {
                continue;
            };
            let x = gx + bw * si as f64;
            let y = f.y(v, max);
            let _ = write!(
                out,
                "<rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{w:.1}\" height=\"{h:.1}\" fill=\"{c}\"><title>{t}</title></rect>",
                w = bw - 2.0,
                h = (f.top + f.plot_h() - y).max(0.0),
                c = colour(si),
                t = escape(&format!("{g} {}: {v:.3}", series[si]))
            );
            if let Some((lo, hi)) = interval {
                let cx = x + (bw - 2.0) / 2.0;
                let _ = write!(
                    out,
                    "<line x1=\"{cx:.1}\" x2=\"{cx:.1}\" y1=\"{a:.1}\" y2=\"{b:.1}\" stroke=\"#333\"/>\
                     <line x1=\"{l:.1}\" x2=\"{r:.1}\" y1=\"{a:.1}\" y2=\"{a:.1}\" stroke=\"#333\"/>\
                     <line x1=\"{l:.1}\" x2=\"{r:.1}\" y1=\"{b:.1}\" y2=\"{b:.1}\" stroke=\"#333\"/>",
                    a = f.y(lo, max),
                    b = f.y(hi, max),
                    l = cx - 3.0,
                    r = cx + 3.0
                );
            }
        }
        let (x, y) = (f.left + gw * (gi as f64 + 0.5), f.top + f.plot_h() + 14.0);
        if 6.0 * g.len() as f64 > gw {
            // Long names: slanted so that neighbours do not overlap.
            let _ = write!(
                out,
                "<text x=\"{x:.1}\" y=\"{y:.1}\" font-size=\"10\" text-anchor=\"end\" transform=\"rotate(-25 {x:.1} {y:.1})\">{g}</text>",
                g = escape(g)
            );
        } else {
            let _ = write!(out, "<text x=\"{x:.1}\" y=\"{y:.1}\" font-size=\"11\" text-anchor=\"middle\">{g}</text>", g = escape(g));
        }
    }
    let shown: Vec<usize> = (0..series.len())
        .filter(|&si| (0..groups.len()).any(|gi| value(gi, si).is_some()))
        .collect();
    legend(&mut out, &f, series, &shown);
    out.push_str("</svg>");
    out
}

/// The unit a duration of up to `longest_s` seconds reads best in, and the
/// factor from seconds to it.
/// The unit of the planner latencies, in the chart and in the table: the
/// one that fits the typical call (the largest p95), so that one slow call
/// does not put every other figure at a few hundredths of the unit.
pub fn latency_unit(costs: &[crate::report::CostRow]) -> (&'static str, f64) {
    let typical = costs
        .iter()
        .filter_map(|c| c.latency_p95_s.or(c.latency_max_s))
        .fold(0.0f64, f64::max);
    time_unit(typical)
}

pub fn time_unit(longest_s: f64) -> (&'static str, f64) {
    if longest_s >= 1.0 {
        ("s", 1.0)
    } else if longest_s >= 1e-3 {
        ("ms", 1e3)
    } else {
        ("µs", 1e6)
    }
}

fn unit_name(unit: &str) -> &'static str {
    match unit {
        "s" => "seconds",
        "ms" => "milliseconds",
        _ => "microseconds",
    }
}

fn nice_max(m: f64) -> f64 {
    if m <= 0.0 {
        return 1.0;
    }
    let p = 10f64.powf(m.log10().floor());
    [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|s| s * p)
        .find(|&v| v >= m)
        .unwrap_or(10.0 * p)
}

/// Stacked bars: one bar per `bars` entry, stacked by `parts`, values in [0, 1].
fn stacked_bars(
    title: &str,
    y_label: &str,
    bars: &[String],
    parts: &[String],
    value: impl Fn(usize, usize) -> f64,
) -> String {
    let width = (120.0 + bars.len() as f64 * 40.0).clamp(640.0, 1100.0);
    let cols = (((width - 56.0) / 170.0) as usize).max(1);
    let rows = parts.len().div_ceil(cols) as f64;
    let f = Frame {
        width,
        height: 300.0 + 16.0 * rows,
        left: 56.0,
        right: 12.0,
        top: 28.0,
        bottom: 64.0 + 16.0 * rows,
    };
    let mut out = String::new();
    open(&mut out, &f, title);
    y_axis(&mut out, &f, 1.0, y_label);
    let bw = f.plot_w() / bars.len().max(1) as f64;
    for (bi, b) in bars.iter().enumerate() {
        let x = f.left + bw * bi as f64 + bw * 0.15;
        let mut acc = 0.0;
        for (pi, p) in parts.iter().enumerate() {
            let v = value(bi, pi);
            if v <= 0.0 {
                continue;
            }
            let (y0, y1) = (f.y(acc + v, 1.0), f.y(acc, 1.0));
            let _ = write!(
                out,
                "<rect x=\"{x:.1}\" y=\"{y0:.1}\" width=\"{w:.1}\" height=\"{h:.1}\" fill=\"{c}\"><title>{t}</title></rect>",
                w = bw * 0.7,
                h = (y1 - y0).max(0.0),
                c = colour(pi),
                t = escape(&format!("{b} {p}: {v:.3}"))
            );
            acc += v;
        }
        let _ = write!(
            out,
            "<text x=\"{x:.1}\" y=\"{y:.1}\" font-size=\"10\" text-anchor=\"end\" transform=\"rotate(-40 {x:.1} {y:.1})\">{b}</text>",
            x = f.left + bw * (bi as f64 + 0.5),
            y = f.top + f.plot_h() + 12.0,
            b = escape(b)
        );
    }
    // Legend in rows that fit the width.
    for (i, p) in parts.iter().enumerate() {
        let x = f.left + 170.0 * (i % cols) as f64;
        let y = f.height - 8.0 - 16.0 * (rows - 1.0 - (i / cols) as f64);
        legend_item(&mut out, x, y, i, p);
    }
    out.push_str("</svg>");
    out
}

/// Step curves over x = 1..=max_x, one per series, values in [0, 1].
fn curves(
    title: &str,
    y_label: &str,
    series: &[String],
    points: impl Fn(usize) -> Vec<(i32, f64)>,
) -> String {
    let f = Frame {
        width: 640.0,
        height: 300.0,
        left: 56.0,
        right: 16.0,
        top: 28.0,
        bottom: 58.0,
    };
    let all: Vec<Vec<(i32, f64)>> = (0..series.len()).map(&points).collect();
    let max_x = all.iter().flatten().map(|p| p.0).max().unwrap_or(1).max(1);
    // One step of room after the last, so that a rise at the last step is
    // drawn inside the frame, not on its border.
    let x = |s: i32| f.left + f.plot_w() * f64::from(s) / f64::from(max_x + 1);
    let mut out = String::new();
    open(&mut out, &f, title);
    y_axis(&mut out, &f, 1.0, y_label);
    let ticks: BTreeSet<i32> = [0, max_x / 4, max_x / 2, 3 * max_x / 4, max_x].into();
    for s in ticks {
        let _ = write!(
            out,
            "<text class=\"tick-x\" x=\"{x:.1}\" y=\"{y:.1}\" font-size=\"10\" text-anchor=\"middle\">{s}</text>",
            x = x(s),
            y = f.top + f.plot_h() + 14.0
        );
    }
    let _ = write!(
        out,
        "<text x=\"{x:.1}\" y=\"{y:.1}\" font-size=\"11\" text-anchor=\"middle\">planning steps</text>",
        x = f.left + f.plot_w() / 2.0,
        y = f.top + f.plot_h() + 28.0
    );
    for (si, pts) in all.iter().enumerate() {
        let mut d = format!("M{:.1},{:.1}", x(0), f.y(0.0, 1.0));
        let mut last = 0.0;
        for &(s, v) in pts {
            let _ = write!(
                d,
                " L{:.1},{:.1} L{:.1},{:.1}",
                x(s),
                f.y(last, 1.0),
                x(s),
                f.y(v, 1.0)
            );
            last = v;
        }
        let _ = write!(d, " L{:.1},{:.1}", x(max_x + 1), f.y(last, 1.0));
        let _ = write!(
            out,
            "<path d=\"{d}\" fill=\"none\" stroke=\"{c}\" stroke-width=\"2\"/>",
            c = colour(si)
        );
    }
    let shown: Vec<usize> = (0..series.len()).filter(|&i| !all[i].is_empty()).collect();
    legend(&mut out, &f, series, &shown);
    out.push_str("</svg>");
    out
}

/// A line over episode time (s): the plots of an episode page. Values below
/// zero are drawn at zero. `marks` are vertical lines with a short label
/// (step boundaries with their actions, a knock-out).
pub fn line_plot(
    title: &str,
    y_label: &str,
    points: &[(f64, f64)],
    end_s: f64,
    marks: &[(f64, String)],
) -> String {
    let f = Frame {
        width: 560.0,
        height: 200.0,
        left: 56.0,
        right: 16.0,
        top: 28.0,
        bottom: 40.0,
    };
    let last = points.iter().map(|p| p.0).fold(end_s, f64::max).max(1e-9);
    let xt = nice_ticks(last, 4);
    let max_x = xt.last().copied().unwrap_or(last);
    let max_y = nice_max(points.iter().map(|p| p.1).fold(0.0f64, f64::max));
    let x = |t: f64| f.left + f.plot_w() * (t / max_x).clamp(0.0, 1.0);
    let mut out = String::new();
    let _ = write!(
        out,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" viewBox=\"0 0 {w} {h}\" width=\"{w}\" height=\"{h}\" style=\"max-width:100%;height:auto\" role=\"img\" aria-label=\"{t}\">\
         <rect width=\"{w}\" height=\"{h}\" fill=\"#fff\"/>\
         <text x=\"{x}\" y=\"16\" font-size=\"13\" font-weight=\"bold\">{t}</text>",
        w = f.width,
        h = f.height,
        x = f.left,
        t = escape(title)
    );
    y_axis(&mut out, &f, max_y, y_label);
    for (v, text) in xt.iter().zip(labels_of(&xt)) {
        let _ = write!(
            out,
            "<text class=\"tick-x\" data-value=\"{v}\" x=\"{:.1}\" y=\"{:.1}\" font-size=\"10\" text-anchor=\"middle\">{text}</text>",
            x(*v),
            f.top + f.plot_h() + 14.0
        );
    }
    let _ = write!(
        out,
        "<text x=\"{:.1}\" y=\"{:.1}\" font-size=\"11\" text-anchor=\"middle\">episode time (s)</text>",
        f.left + f.plot_w() / 2.0,
        f.top + f.plot_h() + 30.0
    );
    for (t, label) in marks {
        let _ = write!(
            out,
            "<line class=\"mark\" x1=\"{x:.1}\" x2=\"{x:.1}\" y1=\"{t0:.1}\" y2=\"{t1:.1}\" stroke=\"#999\" stroke-dasharray=\"3,3\"/><text x=\"{tx:.1}\" y=\"{ty:.1}\" font-size=\"9\" fill=\"#555\">{l}</text>",
            x = x(*t),
            t0 = f.top,
            t1 = f.top + f.plot_h(),
            tx = x(*t) + 2.0,
            ty = f.top + 9.0,
            l = escape(label)
        );
    }
    let mut d = String::new();
    for (i, &(t, v)) in points.iter().enumerate() {
        let _ = write!(
            d,
            "{}{:.1},{:.1}",
            if i == 0 { "M" } else { " L" },
            x(t),
            f.y(v.max(0.0), max_y)
        );
    }
    let _ = write!(
        out,
        "<path d=\"{d}\" fill=\"none\" stroke=\"{}\" stroke-width=\"1.5\"/></svg>",
        colour(0)
    );
    out
}

/// Every chart, keyed by the table it illustrates.
pub fn charts(r: &Report) -> Vec<(&'static str, String)> {
    let mut out = Vec::new();
    let levels: Vec<String> = r.levels.iter().map(|l| format!("level {l}")).collect();
    let rate_bar = |rate: Option<&crate::stats::Rate>| -> Bar {
        rate.and_then(|x| x.rate.map(|v| (v, Some((x.lo, x.hi)))))
    };

    if !r.methods.is_empty() && !r.levels.is_empty() {
        out.push((
            "ablation",
            grouped_bars(
                "Success by clutter level",
                "success rate",
                &levels,
                &r.methods,
                Some(1.0),
                |g, s| rate_bar(r.level_rate(Some(r.levels[g]), &r.methods[s])),
            ),
        ));
        out.push((
            "recovery",
            grouped_bars(
                "Success after a failure feedback",
                "success rate",
                &levels,
                &r.methods,
                Some(1.0),
                |g, s| {
                    rate_bar(
                        r.recovery
                            .iter()
                            .find(|x| x.level == Some(r.levels[g]) && x.method == r.methods[s])
                            .map(|x| &x.rate),
                    )
                },
            ),
        ));
    }
    if !r.targets.is_empty() {
        out.push((
            "objects",
            grouped_bars(
                "Grasp success per attempt, by target",
                "grasp success",
                &r.targets,
                &r.methods,
                Some(1.0),
                |g, s| {
                    rate_bar(
                        r.objects
                            .iter()
                            .find(|o| o.target == r.targets[g] && o.method == r.methods[s])
                            .map(|o| &o.grasps),
                    )
                },
            ),
        ));
    }
    let mut causes: Vec<String> = Vec::new();
    for c in &r.root_causes {
        if !causes.contains(&c.root_cause) {
            causes.push(c.root_cause.clone());
        }
    }
    causes.sort_by_key(|c| {
        crate::taxonomy::ROOT_CAUSES
            .iter()
            .position(|k| k == c)
            .unwrap_or(usize::MAX)
    });
    let groups: Vec<(String, i32)> = r
        .methods
        .iter()
        .flat_map(|m| r.levels.iter().map(move |&l| (m.clone(), l)))
        .collect();
    if !causes.is_empty() {
        let names: Vec<String> = groups.iter().map(|(m, l)| format!("{m} L{l}")).collect();
        out.push((
            "root_causes",
            stacked_bars(
                "Failed episodes by root cause (share of all episodes)",
                "share of episodes",
                &names,
                &causes,
                |b, p| {
                    let (m, l) = &groups[b];
                    r.root_causes
                        .iter()
                        .find(|c| &c.method == m && c.level == *l && c.root_cause == causes[p])
                        .map_or(0.0, |c| c.count as f64 / c.episodes.max(1) as f64)
                },
            ),
        ));
    }
    let mut labels: Vec<String> = Vec::new();
    for e in &r.step_errors {
        if e.per_100_calls.is_some() && !labels.contains(&e.label) {
            labels.push(e.label.clone());
        }
    }
    if !labels.is_empty() {
        out.push((
            "step_errors",
            grouped_bars(
                "Step errors per 100 planner calls",
                "per 100 calls",
                &labels,
                &r.methods,
                None,
                |g, s| {
                    r.step_errors
                        .iter()
                        .find(|e| e.label == labels[g] && e.method == r.methods[s])
                        .and_then(|e| {
                            e.per_100_calls
                                .map(|v| (v, Some((100.0 * e.per_call.lo, 100.0 * e.per_call.hi))))
                        })
                },
            ),
        ));
    }
    if !r.cumulative_curve.is_empty() {
        out.push((
            "cumulative",
            curves(
                "Cumulative success by planning step",
                "success rate",
                &r.methods,
                |s| {
                    r.cumulative_curve
                        .iter()
                        .filter(|c| c.method == r.methods[s])
                        .map(|c| (c.step, c.rate.rate.unwrap_or(0.0)))
                        .collect()
                },
            ),
        ));
    }
    let with_calls: Vec<&crate::report::CostRow> =
        r.costs.iter().filter(|c| c.vlm_calls > 0).collect();
    if !with_calls.is_empty() {
        let names: Vec<String> = with_calls.iter().map(|c| c.method.clone()).collect();
        let stats = ["median".to_string(), "p95".to_string(), "max".to_string()];
        let (unit, scale) = latency_unit(&r.costs);
        out.push((
            "costs",
            grouped_bars(
                &format!("Planner latency per call ({unit})"),
                unit_name(unit),
                &names,
                &stats,
                None,
                |g, s| {
                    let c = with_calls[g];
                    [c.latency_median_s, c.latency_p95_s, c.latency_max_s][s]
                        .map(|v| (v * scale, None))
                },
            ),
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_labels_never_repeat() {
        for max in [
            1e-6, 3e-4, 0.0012, 0.02, 0.25, 0.5, 1.0, 2.5, 7.0, 40.0, 1234.0,
        ] {
            for ticks in [4, 5] {
                let l = tick_labels(max, ticks);
                let distinct: BTreeSet<&String> = l.iter().collect();
                assert_eq!(distinct.len(), l.len(), "{max}: {l:?}");
            }
        }
        assert_eq!(
            tick_labels(1.0, 5),
            ["0.0", "0.2", "0.4", "0.6", "0.8", "1.0"]
        );
        assert_eq!(tick_labels(50.0, 5), ["0", "10", "20", "30", "40", "50"]);
    }

    #[test]
    fn tick_labels_name_the_values_at_their_positions() {
        // 7 s in four intervals: the labels were 0, 2, 4, 5, 7 at 0, 1.75, ...
        assert_eq!(
            tick_labels(7.0, 4),
            ["0.00", "1.75", "3.50", "5.25", "7.00"]
        );
        assert_eq!(nice_ticks(7.0, 4), [0.0, 2.0, 4.0, 6.0, 8.0]);
        assert_eq!(labels_of(&nice_ticks(7.0, 4)), ["0", "2", "4", "6", "8"]);
        assert_eq!(
            labels_of(&nice_ticks(0.9, 4)),
            ["0.00", "0.25", "0.50", "0.75", "1.00"]
        );
        for max in [0.3, 1.0, 7.0, 12.5, 33.0, 140.0] {
            let ticks = nice_ticks(max, 4);
            assert!(
                *ticks.last().unwrap() >= max && ticks.len() <= 6,
                "{max}: {ticks:?}"
            );
            for (v, l) in ticks.iter().zip(labels_of(&ticks)) {
                assert!(
                    (l.parse::<f64>().unwrap() - v).abs() < 1e-9,
                    "{max}: {l} at {v}"
                );
            }
        }
    }

    #[test]
    fn durations_get_a_unit_that_fits_them() {
        assert_eq!(time_unit(0.0004).0, "µs");
        assert_eq!(time_unit(0.004).0, "ms");
        assert_eq!(time_unit(4.0).0, "s");
    }
}
