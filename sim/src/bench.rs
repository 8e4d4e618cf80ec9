//! Clutter-Bench scene generation, following the paper's protocol
//! (appendix "Scene Generation Protocol"): for target T and level N in
//! {2, 4, 6}, T and the first N objects of T's clutter pool; x, y uniform in
//! +-10 cm, yaw uniform in [-pi, pi); at least 6 cm between centres; release
//! 3 mm above resting height; settle 30 steps (0.5 s), measure 60 more
//! (1.0 s); reject and resample if any object moved more than 1 cm.
//!
//! Two additions, both rejections the protocol would make anyway, decided
//! before stepping to save time: a sample whose colliders interpenetrate
//! (the 6 cm rule alone lets large objects, such as the 14 cm ball, overlap
//! deeply and explode) is redrawn; so is a scene that knocks an object out.

use cleartrace_schemas::{PlanarPose, SceneConfig, SceneObject};
use rapier3d::parry::query;
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use crate::catalog::{self, CLUTTER_POOLS};
use crate::error::{Result, SimError};
use crate::rng::SplitMix64;
use crate::world::{to_pose3, yaw_rotation, SimParams, SimWorld};

/// The protocol's numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Protocol {
    pub workspace_half_m: f64,
    pub min_center_distance_m: f64,
    /// Smallest gap between colliders of a sample (interpenetration check).
    pub min_gap_m: f32,
    pub settle_ticks: u32,
    pub measure_ticks: u32,
    pub max_displacement_m: f32,
    /// Obstacles per level: level 1, 2, 3.
    pub obstacles_per_level: [usize; 3],
    pub scenes_per_cell: u32,
    /// Attempts before a cell is declared impossible.
    pub max_attempts: u32,
}

impl Default for Protocol {
    fn default() -> Self {
        Protocol {
            workspace_half_m: 0.10,
            min_center_distance_m: 0.06,
            min_gap_m: 0.001,
            settle_ticks: 30,
            measure_ticks: 60,
            max_displacement_m: 0.01,
            obstacles_per_level: [2, 4, 6],
            scenes_per_cell: 10,
            max_attempts: 20_000,
        }
    }
}

/// One line of the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManifestEntry {
    pub file: String,
    pub scene_id: String,
    pub target: String,
    pub level: u8,
    pub obstacles: usize,
    pub scene_index: u32,
    pub seed: u64,
    /// Samples drawn before this one was accepted.
    pub attempts: u32,
}

/// `manifest.json` of a generated benchmark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub benchmark: String,
    pub seed: u64,
    pub protocol: Protocol,
    pub physics: Vec<(String, String)>,
    pub scenes: Vec<ManifestEntry>,
}

/// The seed of one scene, derived from the benchmark seed and the cell, so
/// that every scene can be generated (and regenerated) on its own.
pub fn scene_seed(seed: u64, target: &str, level: u8, index: u32) -> u64 {
    let mut h = catalog::fnv1a(target.as_bytes()) ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    h ^= (u64::from(level) << 32) | u64::from(index);
    SplitMix64::new(h).next_u64()
}

fn planar_from(pose: &Pose) -> PlanarPose {
    let q = pose.rotation;
    let (x, y, z, w) = (
        f64::from(q.x),
        f64::from(q.y),
        f64::from(q.z),
        f64::from(q.w),
    );
    PlanarPose {
        x_m: f64::from(pose.translation.x),
        y_m: f64::from(pose.translation.y),
        yaw_rad: libm::atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)),
    }
}

/// Generates one scene of a cell; returns it with the number of attempts.
pub fn generate_scene(
    target: &str,
    level: u8,
    index: u32,
    seed: u64,
    protocol: &Protocol,
    params: &SimParams,
) -> Result<(SceneConfig, u32)> {
    let bad = |m: String| SimError::BadScene {
        scene: format!("{target}-l{level}-{index:02}"),
        message: m,
    };
    let pool = CLUTTER_POOLS
        .iter()
        .find(|(t, _)| *t == target)
        .map(|(_, p)| p)
        .ok_or_else(|| bad(format!("{target} is not a Clutter-Bench target")))?;
    let n = *protocol
        .obstacles_per_level
        .get(usize::from(level).wrapping_sub(1))
        .ok_or_else(|| bad(format!("level {level} is not 1, 2 or 3")))?;
    let names: Vec<&str> = std::iter::once(target)
        .chain(pool.iter().copied().take(n))
        .collect();
    let specs: Vec<_> = names
        .iter()
        .map(|n| catalog::lookup(n).ok_or_else(|| SimError::UnknownObject(n.to_string())))
        .collect::<Result<_>>()?;
    let seed = scene_seed(seed, target, level, index);
    let mut rng = SplitMix64::new(seed);
    let h = protocol.workspace_half_m;
    for attempt in 1..=protocol.max_attempts {
        // Sample poses object by object; an object that cannot be placed restarts the scene.
        let mut placed: Vec<(PlanarPose, Pose)> = Vec::new();
        for spec in &specs {
            let mut ok = None;
            for _ in 0..200 {
                let p = PlanarPose {
                    x_m: rng.range(-h, h),
                    y_m: rng.range(-h, h),
                    yaw_rad: rng.range(-core::f64::consts::PI, core::f64::consts::PI),
                };
                let pose = Pose::from_parts(
                    Vector::new(
                        p.x_m as f32,
                        p.y_m as f32,
                        spec.half_extents[2] + params.drop_height_m,
                    ),
                    yaw_rotation(p.yaw_rad),
                );
                let shape = spec.shape();
                let clear = placed.iter().zip(&specs).all(|((q, qpose), qspec)| {
                    let d = libm::hypot(p.x_m - q.x_m, p.y_m - q.y_m);
                    d >= protocol.min_center_distance_m
                        && match query::distance(
                            &pose,
                            shape.as_ref(),
                            qpose,
                            qspec.shape().as_ref(),
                        ) {
                            Ok(sd) => sd.distance >= protocol.min_gap_m,
                            Err(_) => {
                                d >= f64::from(
                                    spec.footprint_radius_m() + qspec.footprint_radius_m(),
                                )
                            }
                        }
                });
                if clear {
                    ok = Some((p, pose));
                    break;
                }
            }
            match ok {
                Some(x) => placed.push(x),
                None => break,
            }
        }
        if placed.len() < specs.len() {
            continue;
        }
        let mut scene = SceneConfig {
            benchmark: "clutter-bench".into(),
            scene_id: format!("{target}-l{level}-{index:02}"),
            target: SceneObject {
                name: target.into(),
                object_id: specs[0].ycb_id.to_string(),
                pose: placed[0].0,
                settled: None,
                geometry: None,
            },
            obstacles: placed[1..]
                .iter()
                .zip(&specs[1..])
                .map(|((p, _), s)| SceneObject {
                    name: s.name.to_string(),
                    object_id: s.ycb_id.to_string(),
                    pose: *p,
                    settled: None,
                    geometry: None,
                })
                .collect(),
            level,
            scene_index: index,
            seed: Some(seed),
        };
        let mut world = SimWorld::new(&scene, params)?;
        for _ in 0..protocol.settle_ticks {
            world.step();
        }
        let before: Vec<Vector> = world
            .objects()
            .iter()
            .map(|o| world.pose(o.body).translation)
            .collect();
        for _ in 0..protocol.measure_ticks {
            world.step();
        }
        let stable = world.objects().iter().zip(&before).all(|(o, b)| {
            (world.pose(o.body).translation - *b).length() <= protocol.max_displacement_m
        });
        if !stable || !world.knocked_out().is_empty() {
            continue;
        }
        // Serialise the settled poses: the episode starts from exactly these.
        let objects = world.objects().to_vec();
        for (i, o) in objects.iter().enumerate() {
            let pose = world.pose(o.body);
            let obj = if i == 0 {
                &mut scene.target
            } else {
                &mut scene.obstacles[i - 1]
            };
            obj.pose = planar_from(&pose);
            obj.settled = Some(to_pose3(&pose));
        }
        return Ok((scene, attempt));
    }
    Err(bad(format!(
        "no stable scene in {} attempts",
        protocol.max_attempts
    )))
}

/// Every scene of the benchmark, in manifest order (target, level, index).
pub fn cells(protocol: &Protocol) -> Vec<(&'static str, u8, u32)> {
    let mut out = Vec::new();
    for (target, _) in CLUTTER_POOLS {
        for level in 1..=3u8 {
            for index in 0..protocol.scenes_per_cell {
                out.push((target, level, index));
            }
        }
    }
    out
}

/// A small fixed scene (apple among two obstacles), for examples and tests.
pub fn example_scene() -> SceneConfig {
    let obj = |name: &str, id: &str, x, y, yaw| SceneObject {
        name: name.into(),
        object_id: id.into(),
        pose: PlanarPose {
            x_m: x,
            y_m: y,
            yaw_rad: yaw,
        },
        settled: None,
        geometry: None,
    };
    SceneConfig {
        benchmark: "example".into(),
        scene_id: "example".into(),
        target: obj("apple", "013_apple", 0.0, 0.0, 0.0),
        obstacles: vec![
            obj("orange", "017_orange", 0.08, 0.01, 0.0),
            obj("foam_brick", "061_foam_brick", -0.01, 0.08, 0.4),
        ],
        level: 1,
        scene_index: 0,
        seed: None,
    }
}

/// Largest scene file read, in bytes.
pub const SCENE_MAX_BYTES: u64 = 1 << 20;

/// The keys each level of a scene file may hold; anything else is a typo or
/// a field this build does not know, and is refused rather than ignored.
const SCENE_KEYS: &[&str] = &[
    "benchmark",
    "scene_id",
    "target",
    "obstacles",
    "level",
    "scene_index",
    "seed",
];
const OBJECT_KEYS: &[&str] = &["name", "object_id", "pose", "settled", "geometry"];
const PLANAR_KEYS: &[&str] = &["x_m", "y_m", "yaw_rad"];
const POSE3_KEYS: &[&str] = &["translation_m", "rotation_xyzw"];

/// Highest settled centre above the table top accepted, in metres (the
/// largest catalog object is about 0.2 m tall).
const SETTLED_Z_MAX_M: f64 = 0.5;
/// How far below the table top a settled centre may be (contact slop).
const SETTLED_Z_MIN_M: f64 = -0.01;

fn unknown_keys(v: &serde_json::Value, allowed: &[&str], at: &str) -> Result<(), String> {
    if let Some(map) = v.as_object() {
        if let Some(k) = map.keys().find(|k| !allowed.contains(&k.as_str())) {
            return Err(format!(
                "unknown field {k:?} in {at} (allowed: {})",
                allowed.join(", ")
            ));
        }
    }
    Ok(())
}

/// Refuses fields the types would silently ignore, at every level.
fn check_fields(v: &serde_json::Value) -> Result<(), String> {
    unknown_keys(v, SCENE_KEYS, "the scene")?;
    let target = v
        .get("target")
        .into_iter()
        .map(|o| (o, "target".to_string()));
    let obstacles = v
        .get("obstacles")
        .and_then(|o| o.as_array())
        .into_iter()
        .flatten()
        .enumerate()
        .map(|(i, o)| (o, format!("obstacles[{i}]")));
    for (o, at) in target.chain(obstacles) {
        unknown_keys(o, OBJECT_KEYS, &at)?;
        if let Some(p) = o.get("pose") {
            unknown_keys(p, PLANAR_KEYS, &format!("{at}.pose"))?;
        }
        if let Some(p) = o.get("settled") {
            unknown_keys(p, POSE3_KEYS, &format!("{at}.settled"))?;
        }
    }
    Ok(())
}

/// The largest yaw a scene may give, in either direction: one full turn.
pub const YAW_MAX_RAD: f64 = 2.0 * core::f64::consts::PI;

/// Checks what the types cannot: ids that name files, unique names, poses
/// that are finite and on the table with a yaw within one turn, unit
/// quaternions.
pub fn check_scene(scene: &SceneConfig) -> Result<(), SceneError> {
    check_scene_text(scene).map_err(SceneError)
}

fn check_scene_text(scene: &SceneConfig) -> Result<(), String> {
    cleartrace_schemas::check_file_name(&scene.scene_id)
        .map_err(|why| format!("scene_id {why}"))?;
    if !(1..=3).contains(&scene.level) {
        return Err(format!("level {} is not 1, 2 or 3", scene.level));
    }
    let mut names = std::collections::BTreeSet::new();
    for o in scene.objects() {
        if let Err(why) = catalog::resolve(o) {
            return Err(format!("object {:?}: {why}", o.name));
        }
        if !names.insert(o.name.as_str()) {
            return Err(format!(
                "two objects are named {:?}; names must be unique in a scene",
                o.name
            ));
        }
        let finite = [o.pose.x_m, o.pose.y_m, o.pose.yaw_rad]
            .iter()
            .all(|v| v.is_finite());
        if !finite || o.pose.x_m.abs() > 1.0 || o.pose.y_m.abs() > 1.0 {
            return Err(format!(
                "object {:?} has a pose off the table: {:?}",
                o.name, o.pose
            ));
        }
        // A yaw of 1e300 is finite, but its sine is noise: one turn either
        // way covers every convention ([-pi, pi) and [0, 2 pi)).
        if o.pose.yaw_rad.abs() > YAW_MAX_RAD {
            return Err(format!(
                "object {:?} has yaw_rad {}, outside [-2 pi, 2 pi] (radians, not degrees)",
                o.name, o.pose.yaw_rad
            ));
        }
        if let Some(p) = &o.settled {
            let finite = p.translation_m.iter().chain(&p.rotation_xyzw);
            if !finite.copied().all(f64::is_finite) {
                return Err(format!(
                    "object {:?} has a non-finite settled pose: {p:?}",
                    o.name
                ));
            }
            let [x, y, z] = p.translation_m;
            let on_table = x.abs() <= f64::from(crate::world::TABLE_HALF_M[0])
                && y.abs() <= f64::from(crate::world::TABLE_HALF_M[1])
                && (SETTLED_Z_MIN_M..=SETTLED_Z_MAX_M).contains(&z);
            if !on_table {
                return Err(format!(
                    "object {:?} has a settled position off the table: [{x}, {y}, {z}] m \
                     (|x| <= {}, |y| <= {}, {SETTLED_Z_MIN_M} <= z <= {SETTLED_Z_MAX_M})",
                    o.name,
                    crate::world::TABLE_HALF_M[0],
                    crate::world::TABLE_HALF_M[1]
                ));
            }
            let norm = p.rotation_xyzw.iter().map(|q| q * q).sum::<f64>().sqrt();
            if (norm - 1.0).abs() > 1e-3 {
                return Err(format!(
                    "object {:?} has a settled rotation of length {norm}, not a unit quaternion",
                    o.name
                ));
            }
        }
    }
    Ok(())
}

/// Reads a scene file (at most [`SCENE_MAX_BYTES`] of JSON), checks it with
/// [`check_scene`] and refuses unknown fields, naming the file in every error.
pub fn read_scene(path: &std::path::Path) -> Result<SceneConfig> {
    use std::io::Read;
    let err = |m: String| SimError::File {
        path: path.to_path_buf(),
        message: m,
    };
    // Checked before opening: opening a FIFO blocks until a writer comes,
    // and a device may never end.
    let kind = |m: &std::fs::Metadata| {
        if m.is_dir() {
            Some("is a directory, expected a scene file")
        } else if !m.is_file() {
            Some("is not a regular file (a FIFO, socket or device), expected a scene file")
        } else {
            None
        }
    };
    let meta = std::fs::metadata(path).map_err(|e| err(e.to_string()))?;
    if let Some(m) = kind(&meta) {
        return Err(err(m.into()));
    }
    let f = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
    if let Some(m) = f.metadata().ok().as_ref().and_then(kind) {
        return Err(err(m.into()));
    }
    let mut text = String::new();
    f.take(SCENE_MAX_BYTES + 1)
        .read_to_string(&mut text)
        .map_err(|e| err(format!("not UTF-8 text: {e}")))?;
    if text.len() as u64 > SCENE_MAX_BYTES {
        return Err(err(format!(
            "larger than the {SCENE_MAX_BYTES} byte limit: not a scene file"
        )));
    }
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| err(format!("not a scene: {e}")))?;
    check_fields(&value).map_err(err)?;
    let scene: SceneConfig =
        serde_json::from_value(value).map_err(|e| err(format!("not a scene: {e}")))?;
    check_scene(&scene).map_err(|e| err(e.0))?;
    Ok(scene)
}

/// What is wrong with a scene beyond what its types check: the field and the problem.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct SceneError(pub String);
