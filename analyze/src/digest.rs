//! A plain-text account of what one recording holds, step by step, for a
//! person to read and judge: the scene, each action and the planner's
//! reason, what the skill said, and the trajectory on a coarse time grid
//! (hand height, target height, fingers on the target, hand links pressing
//! obstacles, obstacles displaced). It states measurements only: nothing
//! of the failure taxonomy (no root cause, phase or label) goes into it, so
//! that judgements written from it can check the taxonomy's rules without
//! having been told their answers (`docs/TAXONOMY.md`, "How far to trust
//! it"). `cleartrace inspect --digest` prints it.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use cleartrace_record::Episode;
use cleartrace_schemas::{ObjectRole, StepRecord, TrajectorySample};

/// The time grid of the tables (s): finer than a grasp's phases (the
/// close takes about 1 s), as fine as the 10 Hz obstacle poses allow at
/// half their rate.
pub const GRID_S: f64 = 0.2;
/// Obstacle displacements below this (m) are left out of the tables: the
/// pose noise of a resting object is far smaller, a nudge is larger.
const SHOWN_MOVE_M: f64 = 0.005;
/// A row equal to the one before within this (m) is folded into it.
const SAME_M: f64 = 0.002;
/// An object whose centre is this far below the table top (z = 0) has
/// fallen off the table: its height says nothing more.
const OFF_TABLE_Z_M: f64 = -0.05;

/// Where the target ended, from its recorded lift: a target far below its
/// start has fallen off the table.
fn target_at(lift_m: f64) -> String {
    if lift_m < OFF_TABLE_Z_M {
        "target fallen off the table".into()
    } else {
        format!("target {} cm above its start", cm(lift_m))
    }
}

/// A height above the start in cm, or "off table" for an object below the table top.
fn rise(dz_m: f64, z_m: f64) -> String {
    if z_m < OFF_TABLE_Z_M {
        "off table".into()
    } else {
        cm(dz_m)
    }
}

fn secs(t_ns: u64) -> f64 {
    t_ns as f64 * 1e-9
}

fn cm(m: f64) -> String {
    let v = m * 100.0;
    // No "-0.0".
    if v.abs() < 0.05 {
        "0.0".into()
    } else {
        format!("{v:.1}")
    }
}

fn planar(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    (planar(a, b).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn enum_str<T: serde::Serialize>(v: &T) -> String {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::String(s)) => s,
        Ok(other) => other.to_string(),
        Err(_) => "?".into(),
    }
}

/// One row of a step's table: what held at a grid time, with the contacts
/// and the largest finger count of the interval that ends there.
#[derive(Debug, Clone, PartialEq)]
struct Row {
    t_s: f64,
    tcp_z_m: f64,
    target_dz_m: f64,
    target_z_m: f64,
    fingers: u32,
    /// (link, object) -> largest force in the interval (N).
    contacts: BTreeMap<(String, String), f64>,
    /// object -> (planar displacement, height change) from the step's start
    /// (m); `None` once it has fallen off the table.
    moved: BTreeMap<String, Option<(f64, f64)>>,
}

impl Row {
    fn quiet_like(&self, prev: &Row) -> bool {
        self.contacts.is_empty()
            && prev.contacts.is_empty()
            && self.fingers == prev.fingers
            && (rise(self.target_dz_m, self.target_z_m) == rise(prev.target_dz_m, prev.target_z_m))
            && ((self.target_z_m < OFF_TABLE_Z_M && prev.target_z_m < OFF_TABLE_Z_M)
                || (self.target_dz_m - prev.target_dz_m).abs() <= SAME_M)
            && self.moved.len() == prev.moved.len()
            && self
                .moved
                .iter()
                .all(|(k, m)| match (m, prev.moved.get(k)) {
                    (None, Some(None)) => true,
                    (Some((d, z)), Some(Some((pd, pz)))) => {
                        (d - pd).abs() <= SAME_M && (z - pz).abs() <= SAME_M
                    }
                    _ => false,
                })
    }

    fn line(&self, tcp_from_m: Option<f64>, t_from_s: Option<f64>) -> String {
        let t = match t_from_s {
            Some(a) => format!("{a:6.2}-{:.2}", self.t_s),
            None => format!("{:6.2}", self.t_s),
        };
        let tcp = match tcp_from_m {
            Some(a) => format!("{}->{}", cm(a), cm(self.tcp_z_m)),
            None => cm(self.tcp_z_m),
        };
        let contacts = if self.contacts.is_empty() {
            "-".to_string()
        } else {
            self.contacts
                .iter()
                .map(|((link, obj), f)| format!("{link}>{obj} {f:.0}N"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let moved = if self.moved.is_empty() {
            "-".to_string()
        } else {
            self.moved
                .iter()
                .map(|(o, m)| match m {
                    None => format!("{o} off the table"),
                    Some((d, z)) if z.abs() >= 0.01 => {
                        format!("{o} {} (z {:+.1})", cm(*d), z * 100.0)
                    }
                    Some((d, _)) => format!("{o} {}", cm(*d)),
                })
                .collect::<Vec<_>>()
                .join(", ")
        };
        format!(
            "  {t:<13} {tcp:>11} {:>9} {:>4}  {contacts} | {moved}\n",
            rise(self.target_dz_m, self.target_z_m),
            self.fingers
        )
    }
}

/// The rows of a step: one per grid time from the first sample to the last.
fn rows(s: &StepRecord, target_z0: f64) -> Vec<Row> {
    let samples = &s.trajectory.samples;
    let Some(first) = samples.first() else {
        return Vec::new();
    };
    let start: BTreeMap<&str, [f64; 3]> = s
        .observation
        .objects
        .iter()
        .filter(|o| o.role == ObjectRole::Obstacle)
        .map(|o| (o.name.as_str(), o.world_from_object.translation_m))
        .collect();
    let t0 = first.t_ns;
    let last = samples[samples.len() - 1].t_ns;
    let grid_ns = (GRID_S * 1e9) as u64;
    let mut out = Vec::new();
    let mut i = 0usize;
    let mut poses: Option<&TrajectorySample> = None;
    let mut t = t0;
    loop {
        let mut fingers = 0;
        let mut contacts: BTreeMap<(String, String), f64> = BTreeMap::new();
        let mut at = &samples[i.min(samples.len() - 1)];
        while i < samples.len() && samples[i].t_ns <= t {
            let x = &samples[i];
            fingers = fingers.max(x.finger_contacts);
            for c in &x.obstacle_contacts {
                let f = contacts
                    .entry((c.link.clone(), c.object.clone()))
                    .or_insert(0.0);
                *f = f.max(c.force_n);
            }
            if !x.obstacle_poses.is_empty() {
                poses = Some(x);
            }
            at = x;
            i += 1;
        }
        let moved = poses
            .map(|p| {
                p.obstacle_poses
                    .iter()
                    .filter_map(|o| {
                        let s0 = start.get(o.name.as_str())?;
                        let now = o.world_from_object.translation_m;
                        if now[2] < OFF_TABLE_Z_M {
                            return Some((o.name.clone(), None));
                        }
                        (dist(now, *s0) >= SHOWN_MOVE_M)
                            .then(|| (o.name.clone(), Some((planar(now, *s0), now[2] - s0[2]))))
                    })
                    .collect()
            })
            .unwrap_or_default();
        out.push(Row {
            t_s: secs(t),
            tcp_z_m: at.world_from_tcp.translation_m[2],
            target_dz_m: at.world_from_target.translation_m[2] - target_z0,
            target_z_m: at.world_from_target.translation_m[2],
            fingers,
            contacts,
            moved,
        });
        if t >= last {
            break;
        }
        t = (t + grid_ns).min(last);
    }
    out
}

/// Moments of a step worth a line: the target's first rise past 2 cm and
/// 15 cm, its longest time at or above 15 cm, the first finger contact.
fn events(s: &StepRecord, target_z0: f64, success_height_m: f64) -> Vec<String> {
    let samples = &s.trajectory.samples;
    let mut out = Vec::new();
    if let Some(x) = samples.iter().find(|x| x.finger_contacts > 0) {
        out.push(format!(
            "first finger on the target at {:.2} s",
            secs(x.t_ns)
        ));
    }
    for h in [0.02, success_height_m] {
        if let Some(x) = samples
            .iter()
            .find(|x| x.world_from_target.translation_m[2] - target_z0 >= h)
        {
            out.push(format!(
                "target first {} cm above its start at {:.2} s",
                cm(h),
                secs(x.t_ns)
            ));
        }
    }
    let peak = samples
        .iter()
        .map(|x| x.world_from_target.translation_m[2] - target_z0)
        .fold(f64::NEG_INFINITY, f64::max);
    if peak.is_finite() {
        let at = samples
            .iter()
            .find(|x| x.world_from_target.translation_m[2] - target_z0 >= peak)
            .map_or(0.0, |x| secs(x.t_ns));
        out.push(format!("target's highest: {} cm at {at:.2} s", cm(peak)));
    }
    // The longest run at or above the success height, in samples and in
    // time from its first to its last sample.
    let (mut run, mut best, mut run_from, mut best_span) = (0u32, 0u32, 0u64, (0u64, 0u64));
    for x in samples {
        if x.world_from_target.translation_m[2] - target_z0 >= success_height_m {
            if run == 0 {
                run_from = x.t_ns;
            }
            run += 1;
            if run > best {
                best = run;
                best_span = (run_from, x.t_ns);
            }
        } else {
            run = 0;
        }
    }
    if best > 0 {
        out.push(format!(
            "longest stretch at or above {} cm: {best} samples at {:.2} Hz, {:.2}-{:.2} s",
            cm(success_height_m),
            s.trajectory.control_rate_hz,
            secs(best_span.0),
            secs(best_span.1)
        ));
    }
    out
}

/// The digest of one episode.
pub fn digest(ep: &Episode, name: &str) -> String {
    let h = &ep.header;
    let mut o = String::new();
    let target = ep.steps.first().and_then(|s| {
        s.observation
            .objects
            .iter()
            .find(|x| x.role == ObjectRole::Target)
    });
    let target_name = target.map_or(h.scene.target.name.as_str(), |t| t.name.as_str());
    let _ = writeln!(o, "# episode {name}");
    let _ = writeln!(
        o,
        "method {} | planner {} | scene {} (level {}) | target {}",
        h.method.as_str(),
        enum_str(&h.planner.kind),
        h.scene.scene_id,
        h.scene.level,
        target_name
    );
    match &ep.outcome {
        Some(out) => {
            let result = match out.success {
                Some(true) => "success",
                Some(false) => "failure",
                None => "unknown",
            };
            let _ = writeln!(
                o,
                "recorded result: {result}; the loop stopped: {}; {} steps, {} replans, {:.2} s of episode time",
                enum_str(&out.termination),
                out.steps,
                out.replans,
                out.episode_time_s
            );
            let _ = writeln!(
                o,
                "recorded at the end: {}, highest {} cm, longest hold at the success height {:.3} s",
                target_at(out.final_target_lift_m),
                cm(out.max_target_lift_m),
                out.hold_time_s
            );
        }
        None => {
            let _ = writeln!(o, "recorded result: none (the file has no outcome)");
        }
    }
    if let Some(d) = &ep.report.damage {
        let _ = writeln!(o, "the file is damaged: {d}");
    }
    let success_height_m = 0.15;
    let _ = writeln!(
        o,
        "success (the paper): the target 15 cm above its start, held 2 s{}",
        match crate::pages::bound_m(ep) {
            Some(b) => format!(
                "; an object whose centre leaves |x|, |y| <= {} cm is knocked out; the table top is z = 0",
                cm(b)
            ),
            None => String::new(),
        }
    );
    let Some(first) = ep.steps.first() else {
        let _ = writeln!(o, "\nno complete step");
        return o;
    };
    let target_p = target.map(|t| t.world_from_object.translation_m);
    let target_z0 = target_p.map_or(0.0, |p| p[2]);
    let footprint = |s: Option<[f64; 3]>| s.map_or(0.0, |s| s[0].max(s[1]) / 2.0);
    let _ = writeln!(
        o,
        "\n## objects at the start (cm; x, y from the table centre; gap: centre distance less both footprint radii)"
    );
    let mut objs: Vec<_> = first.observation.objects.iter().collect();
    objs.sort_by(|a, b| {
        let d = |x: &&cleartrace_schemas::DetectedObject| {
            target_p.map_or(0.0, |p| planar(x.world_from_object.translation_m, p))
        };
        (a.role != ObjectRole::Target)
            .cmp(&(b.role != ObjectRole::Target))
            .then(d(a).total_cmp(&d(b)))
    });
    let tsize = target.and_then(|t| t.size_m);
    for x in objs {
        let p = x.world_from_object.translation_m;
        let size = x.size_m.map_or("size unknown".to_string(), |s| {
            format!("size {}x{}x{}", cm(s[0]), cm(s[1]), cm(s[2]))
        });
        let role = if x.role == ObjectRole::Target {
            "target  "
        } else {
            "obstacle"
        };
        let rel = match (x.role, target_p) {
            (ObjectRole::Obstacle, Some(tp)) => {
                let d = planar(p, tp);
                format!(
                    ", {} from the target, gap {}",
                    cm(d),
                    cm(d - footprint(x.size_m) - footprint(tsize))
                )
            }
            _ => String::new(),
        };
        let _ = writeln!(
            o,
            "{role} {} ({}) {size} at ({}, {}){rel}",
            x.name,
            x.object_id,
            cm(p[0]),
            cm(p[1])
        );
    }
    for s in &ep.steps {
        step_digest(&mut o, s, target_z0, success_height_m);
    }
    o
}

fn step_digest(o: &mut String, s: &StepRecord, target_z0: f64, success_height_m: f64) {
    let t_start = secs(s.observation.t_ns);
    let t_end = secs(s.outcome.t_end_ns);
    let _ = writeln!(
        o,
        "\n## step {} | t {t_start:.2}-{t_end:.2} s | {}",
        s.step(),
        s.action.display()
    );
    if !s.action.reason.is_empty() {
        let _ = writeln!(o, "planner's reason: {:?}", s.action.reason);
    }
    if let Some(e) = &s.action.error {
        let _ = writeln!(o, "reply rejected: {} ({})", enum_str(&e.code), e.message);
    }
    let f = &s.outcome.feedback;
    let _ = writeln!(
        o,
        "skill said: {}{}{}",
        if f.success { "success" } else { "failure" },
        f.error
            .as_ref()
            .map(|e| format!(", {}", enum_str(e)))
            .unwrap_or_default(),
        if f.message.is_empty() {
            String::new()
        } else {
            format!(": {:?}", f.message)
        }
    );
    let ko: Vec<String> = s
        .outcome
        .knocked_out
        .iter()
        .enumerate()
        .map(|(i, n)| match s.outcome.knocked_out_t_ns.get(i) {
            Some(t) => format!("{n} (first seen outside at {:.2} s)", secs(*t)),
            None => n.clone(),
        })
        .collect();
    let _ = writeln!(
        o,
        "recorded step outcome: {} at the end; left the workspace: {}",
        target_at(s.outcome.target_lift_m),
        if ko.is_empty() {
            "nothing".into()
        } else {
            ko.join(", ")
        }
    );
    let rows = rows(s, target_z0);
    if rows.is_empty() {
        let _ = writeln!(o, "no trajectory samples");
        return;
    }
    let _ = writeln!(
        o,
        "every {GRID_S} s (episode time; hand TCP height cm; target height above its start cm; fingers on the target, most in the interval; hand links pressing obstacles, largest force in the interval | obstacles displaced from where this step found them, cm, 10 Hz poses; quiet rows folded):"
    );
    let _ = writeln!(
        o,
        "  {:<13} {:>11} {:>9} {:>4}  contacts | moved",
        "t s", "tcp z", "target", "fing"
    );
    let mut k = 0;
    while k < rows.len() {
        let mut j = k;
        while j + 1 < rows.len() && rows[j + 1].quiet_like(&rows[k]) {
            j += 1;
        }
        if j > k + 1 {
            o.push_str(&rows[k].line(None, None));
            o.push_str(&rows[j].line(Some(rows[k].tcp_z_m), Some(rows[k + 1].t_s)));
            k = j + 1;
        } else {
            o.push_str(&rows[k].line(None, None));
            k += 1;
        }
    }
    for e in events(s, target_z0, success_height_m) {
        let _ = writeln!(o, "- {e}");
    }
    // Where everything was at the end of the step.
    if !s.outcome.objects_after.is_empty() {
        let mut moved = Vec::new();
        for a in &s.outcome.objects_after {
            let Some(b) = s.observation.objects.iter().find(|x| x.name == a.name) else {
                continue;
            };
            let p = a.world_from_object.translation_m;
            let d = dist(p, b.world_from_object.translation_m);
            if d < SHOWN_MOVE_M {
                continue;
            }
            let place = if p[2] < -0.05 {
                " (fallen off the table)".to_string()
            } else {
                format!(" (now at {}, {})", cm(p[0]), cm(p[1]))
            };
            moved.push(if p[2] < -0.05 {
                format!("{}{place}", a.name)
            } else {
                format!("{} {}{place}", a.name, cm(d))
            });
        }
        let _ = writeln!(
            o,
            "moved over the step (cm): {}",
            if moved.is_empty() {
                "nothing".into()
            } else {
                moved.join("; ")
            }
        );
    }
}
