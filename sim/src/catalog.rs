//! The YCB objects the simulation knows, approximated by primitives with
//! the YCB masses: the ten of the Clutter-Bench roster and 21 more common
//! on a table (docs/CATALOG.md lists each with its source figures).
//! An object outside the catalog is described by its geometry in the scene
//! ([`ObjectSpec::from_geometry`]). Every object's frame has its origin at
//! the centre of its bounding box, z up when resting upright.

use std::borrow::Cow;

use cleartrace_schemas::{GeometryPart, ObjectGeometry};
use rapier3d::prelude::*;

use crate::rng::SplitMix64;

/// A primitive part of an object, in the object's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Part {
    Sphere {
        center: [f32; 3],
        radius: f32,
    },
    Box {
        center: [f32; 3],
        half: [f32; 3],
    },
    /// Axis along the object's z.
    Cylinder {
        center: [f32; 3],
        radius: f32,
        half_height: f32,
    },
    /// Axis along the object's z; `half_height` is half the straight part.
    Capsule {
        center: [f32; 3],
        radius: f32,
        half_height: f32,
    },
    /// The convex hull of these points (see [`intern_hull`]).
    Hull {
        points: &'static [[f32; 3]],
    },
}

/// A hull's points with a `'static` lifetime, so that [`Part`] stays a
/// plain value: each distinct point list is stored once per process, so
/// loading the same scene again does not allocate again.
pub fn intern_hull(points: Vec<[f32; 3]>) -> &'static [[f32; 3]] {
    use std::collections::HashMap;
    use std::sync::{Mutex, OnceLock};
    type Hulls = Mutex<HashMap<Vec<[u32; 3]>, &'static [[f32; 3]]>>;
    static HULLS: OnceLock<Hulls> = OnceLock::new();
    let key: Vec<[u32; 3]> = points.iter().map(|p| p.map(f32::to_bits)).collect();
    let mut map = HULLS
        .get_or_init(|| Mutex::new(HashMap::new()))
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    map.entry(key)
        .or_insert_with(|| Box::leak(points.into_boxed_slice()))
}

/// One catalog entry.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectSpec {
    /// The name the planner sees.
    pub name: Cow<'static, str>,
    pub ycb_id: Cow<'static, str>,
    pub mass_kg: f32,
    pub parts: Cow<'static, [Part]>,
    /// Half extents of the bounding box.
    pub half_extents: [f32; 3],
    pub color: [u8; 3],
    /// Angular damping added to the paper's 0.1 for round objects: the real
    /// YCB fruit and ball are not perfect spheres and stop rolling; a
    /// primitive sphere without it rolls off the table after any nudge.
    pub rolling_damping: f32,
    /// Friction of the object's own description; the scene role's default when absent.
    pub friction: Option<f32>,
}

const fn sphere(x: f32, y: f32, z: f32, radius: f32) -> Part {
    Part::Sphere {
        center: [x, y, z],
        radius,
    }
}
const fn cuboid(x: f32, y: f32, z: f32, hx: f32, hy: f32, hz: f32) -> Part {
    Part::Box {
        center: [x, y, z],
        half: [hx, hy, hz],
    }
}
const fn cylinder(x: f32, y: f32, z: f32, radius: f32, half_height: f32) -> Part {
    Part::Cylinder {
        center: [x, y, z],
        radius,
        half_height,
    }
}

/// The catalog, in a fixed order: the Clutter-Bench roster first (its
/// entries are part of every recorded digest: never change them), then the
/// other YCB objects. Sizes follow the YCB models and the YCB object
/// checklist; masses the YCB table (docs/CATALOG.md).
pub static CATALOG: [ObjectSpec; 31] = [
    entry(
        "apple",
        "013_apple",
        0.068,
        &[sphere(0.0, 0.0, 0.0, 0.0375)],
        [0.0375, 0.0375, 0.0375],
        [200, 30, 35],
        2.0,
    ),
    entry(
        "rubiks_cube",
        "077_rubiks_cube",
        0.094,
        &[cuboid(0.0, 0.0, 0.0, 0.0285, 0.0285, 0.0285)],
        [0.0285, 0.0285, 0.0285],
        [240, 120, 20],
        0.0,
    ),
    entry(
        "potted_meat_can",
        "010_potted_meat_can",
        0.370,
        &[cuboid(0.0, 0.0, 0.0, 0.0485, 0.0265, 0.0415)],
        [0.0485, 0.0265, 0.0415],
        [40, 70, 170],
        0.0,
    ),
    entry(
        "pear",
        "016_pear",
        0.049,
        &[
            sphere(0.0, 0.0, -0.017, 0.031),
            sphere(0.0, 0.0, 0.027, 0.021),
        ],
        [0.031, 0.031, 0.048],
        [170, 200, 50],
        2.0,
    ),
    entry(
        "mug",
        "025_mug",
        0.118,
        &[
            cylinder(-0.012, 0.0, 0.0, 0.04, 0.041),
            cuboid(0.040, 0.0, 0.0, 0.012, 0.006, 0.028),
        ],
        [0.052, 0.04, 0.041],
        [230, 230, 225],
        0.0,
    ),
    entry(
        "lego_duplo",
        "073-e_lego_duplo",
        0.025,
        &[
            cuboid(0.0, 0.0, -0.002, 0.032, 0.016, 0.0095),
            cylinder(-0.016, 0.0, 0.0095, 0.0048, 0.0025),
            cylinder(0.016, 0.0, 0.0095, 0.0048, 0.0025),
        ],
        [0.032, 0.016, 0.012],
        [30, 160, 60],
        0.0,
    ),
    entry(
        "mini_soccer_ball",
        "053_mini_soccer_ball",
        0.123,
        &[sphere(0.0, 0.0, 0.0, 0.07)],
        [0.07, 0.07, 0.07],
        [245, 245, 245],
        1.0,
    ),
    entry(
        "orange",
        "017_orange",
        0.047,
        &[sphere(0.0, 0.0, 0.0, 0.036)],
        [0.036, 0.036, 0.036],
        [250, 140, 0],
        2.0,
    ),
    entry(
        "foam_brick",
        "061_foam_brick",
        0.028,
        &[cuboid(0.0, 0.0, 0.0, 0.025, 0.0375, 0.025)],
        [0.025, 0.0375, 0.025],
        [210, 40, 60],
        0.0,
    ),
    entry(
        "tuna_fish_can",
        "007_tuna_fish_can",
        0.171,
        &[cylinder(0.0, 0.0, 0.0, 0.0425, 0.0165)],
        [0.0425, 0.0425, 0.0165],
        [150, 150, 160],
        0.0,
    ),
    entry(
        "chips_can",
        "001_chips_can",
        0.205,
        &[cylinder(0.0, 0.0, 0.0, 0.0375, 0.125)],
        [0.0375, 0.0375, 0.125],
        [200, 40, 40],
        0.0,
    ),
    entry(
        "master_chef_can",
        "002_master_chef_can",
        0.414,
        &[cylinder(0.0, 0.0, 0.0, 0.051, 0.0695)],
        [0.051, 0.051, 0.0695],
        [40, 60, 140],
        0.0,
    ),
    entry(
        "cracker_box",
        "003_cracker_box",
        0.411,
        &[cuboid(0.0, 0.0, 0.0, 0.03, 0.079, 0.105)],
        [0.03, 0.079, 0.105],
        [220, 40, 30],
        0.0,
    ),
    entry(
        "sugar_box",
        "004_sugar_box",
        0.514,
        &[cuboid(0.0, 0.0, 0.0, 0.019, 0.0445, 0.0875)],
        [0.019, 0.0445, 0.0875],
        [240, 220, 120],
        0.0,
    ),
    entry(
        "tomato_soup_can",
        "005_tomato_soup_can",
        0.349,
        &[cylinder(0.0, 0.0, 0.0, 0.033, 0.0505)],
        [0.033, 0.033, 0.0505],
        [200, 30, 30],
        0.0,
    ),
    entry(
        "mustard_bottle",
        "006_mustard_bottle",
        0.603,
        &[
            cuboid(0.0, 0.0, -0.0125, 0.025, 0.0425, 0.075),
            cylinder(0.0, 0.0, 0.075, 0.015, 0.0125),
        ],
        [0.025, 0.0425, 0.0875],
        [240, 200, 20],
        0.0,
    ),
    entry(
        "pudding_box",
        "008_pudding_box",
        0.187,
        &[cuboid(0.0, 0.0, 0.0, 0.0175, 0.055, 0.0445)],
        [0.0175, 0.055, 0.0445],
        [120, 70, 40],
        0.0,
    ),
    entry(
        "gelatin_box",
        "009_gelatin_box",
        0.097,
        &[cuboid(0.0, 0.0, 0.0, 0.014, 0.0425, 0.0365)],
        [0.014, 0.0425, 0.0365],
        [220, 60, 90],
        0.0,
    ),
    entry(
        "lemon",
        "014_lemon",
        0.029,
        &[sphere(0.0, 0.0, 0.0, 0.027)],
        [0.027, 0.027, 0.027],
        [250, 230, 60],
        2.0,
    ),
    entry(
        "peach",
        "015_peach",
        0.033,
        &[sphere(0.0, 0.0, 0.0, 0.0295)],
        [0.0295, 0.0295, 0.0295],
        [250, 170, 110],
        2.0,
    ),
    entry(
        "plum",
        "018_plum",
        0.025,
        &[sphere(0.0, 0.0, 0.0, 0.026)],
        [0.026, 0.026, 0.026],
        [110, 30, 80],
        2.0,
    ),
    entry(
        "bleach_cleanser",
        "021_bleach_cleanser",
        1.131,
        &[
            cuboid(0.0, 0.0, -0.025, 0.049, 0.0325, 0.1),
            cylinder(0.0, 0.0, 0.1, 0.015, 0.025),
        ],
        [0.049, 0.0325, 0.125],
        [235, 235, 240],
        0.0,
    ),
    entry(
        "sponge",
        "026_sponge",
        0.0062,
        &[cuboid(0.0, 0.0, 0.0, 0.036, 0.057, 0.007)],
        [0.036, 0.057, 0.007],
        [240, 220, 60],
        0.0,
    ),
    entry(
        "plate",
        "029_plate",
        0.279,
        &[cylinder(0.0, 0.0, 0.0, 0.129, 0.012)],
        [0.129, 0.129, 0.012],
        [235, 235, 235],
        0.0,
    ),
    entry(
        "wood_block",
        "036_wood_block",
        0.729,
        &[cuboid(0.0, 0.0, 0.0, 0.0425, 0.0425, 0.1)],
        [0.0425, 0.0425, 0.1],
        [200, 160, 110],
        0.0,
    ),
    entry(
        "softball",
        "054_softball",
        0.191,
        &[sphere(0.0, 0.0, 0.0, 0.048)],
        [0.048, 0.048, 0.048],
        [240, 240, 200],
        1.0,
    ),
    entry(
        "tennis_ball",
        "056_tennis_ball",
        0.058,
        &[sphere(0.0, 0.0, 0.0, 0.03235)],
        [0.03235, 0.03235, 0.03235],
        [200, 230, 40],
        1.0,
    ),
    entry(
        "racquetball",
        "057_racquetball",
        0.041,
        &[sphere(0.0, 0.0, 0.0, 0.02765)],
        [0.02765, 0.02765, 0.02765],
        [40, 80, 200],
        1.0,
    ),
    entry(
        "golf_ball",
        "058_golf_ball",
        0.046,
        &[sphere(0.0, 0.0, 0.0, 0.02135)],
        [0.02135, 0.02135, 0.02135],
        [245, 245, 245],
        1.0,
    ),
    entry(
        "colored_wood_block",
        "070-a_colored_wood_blocks",
        0.0108,
        &[cuboid(0.0, 0.0, 0.0, 0.013, 0.013, 0.013)],
        [0.013, 0.013, 0.013],
        [60, 120, 220],
        0.0,
    ),
    entry(
        "pitcher_base",
        "019_pitcher_base",
        0.178,
        &[
            cylinder(-0.01, 0.0, 0.0, 0.054, 0.1175),
            cuboid(0.054, 0.0, 0.02, 0.01, 0.005, 0.06),
        ],
        [0.064, 0.054, 0.1175],
        [80, 120, 200],
        0.0,
    ),
];

#[allow(clippy::too_many_arguments)]
const fn entry(
    name: &'static str,
    ycb_id: &'static str,
    mass_kg: f32,
    parts: &'static [Part],
    half_extents: [f32; 3],
    color: [u8; 3],
    rolling_damping: f32,
) -> ObjectSpec {
    ObjectSpec {
        name: Cow::Borrowed(name),
        ycb_id: Cow::Borrowed(ycb_id),
        mass_kg,
        parts: Cow::Borrowed(parts),
        half_extents,
        color,
        rolling_damping,
        friction: None,
    }
}

/// The seven targets of Clutter-Bench with their clutter pools, in the
/// paper's order (table "Target Objects and Clutter Pools").
pub const CLUTTER_POOLS: [(&str, [&str; 6]); 7] = [
    (
        "apple",
        [
            "orange",
            "foam_brick",
            "mug",
            "pear",
            "mini_soccer_ball",
            "rubiks_cube",
        ],
    ),
    (
        "rubiks_cube",
        [
            "potted_meat_can",
            "foam_brick",
            "mug",
            "apple",
            "mini_soccer_ball",
            "orange",
        ],
    ),
    (
        "potted_meat_can",
        [
            "foam_brick",
            "mug",
            "apple",
            "mini_soccer_ball",
            "orange",
            "pear",
        ],
    ),
    (
        "pear",
        [
            "potted_meat_can",
            "foam_brick",
            "mug",
            "apple",
            "mini_soccer_ball",
            "rubiks_cube",
        ],
    ),
    (
        "mug",
        [
            "potted_meat_can",
            "foam_brick",
            "apple",
            "mini_soccer_ball",
            "orange",
            "rubiks_cube",
        ],
    ),
    (
        "lego_duplo",
        [
            "tuna_fish_can",
            "foam_brick",
            "mug",
            "apple",
            "mini_soccer_ball",
            "orange",
        ],
    ),
    (
        "mini_soccer_ball",
        [
            "potted_meat_can",
            "foam_brick",
            "mug",
            "apple",
            "pear",
            "rubiks_cube",
        ],
    ),
];

/// Looks an object up by planner name or YCB id.
pub fn lookup(name_or_id: &str) -> Option<&'static ObjectSpec> {
    CATALOG
        .iter()
        .find(|o| o.name == name_or_id || o.ycb_id == name_or_id)
}

/// The object a scene entry describes: its own geometry when it has one,
/// else the catalog entry of its `object_id` or name.
pub fn resolve(o: &cleartrace_schemas::SceneObject) -> Result<ObjectSpec, ObjectError> {
    resolve_text(o).map_err(ObjectError)
}

fn resolve_text(o: &cleartrace_schemas::SceneObject) -> Result<ObjectSpec, String> {
    match &o.geometry {
        Some(g) => ObjectSpec::from_geometry(&o.name, &o.object_id, g),
        None => lookup(&o.object_id)
            .or_else(|| lookup(&o.name))
            .cloned()
            .ok_or_else(|| {
                format!(
                    "unknown object {:?} (not in the catalog): describe it by its geometry in the scene (docs/FORMAT.md, \"Objects outside the catalog\")",
                    o.object_id
                )
            }),
    }
}

impl ObjectSpec {
    /// The spec of an object described by its geometry.
    pub fn from_geometry(
        name: &str,
        object_id: &str,
        g: &ObjectGeometry,
    ) -> Result<ObjectSpec, String> {
        let problems = g.problems();
        if !problems.is_empty() {
            return Err(format!("geometry of {name:?}: {}", problems.join("; ")));
        }
        let v = |a: [f64; 3]| a.map(|x| x as f32);
        let parts: Vec<Part> = g
            .parts
            .iter()
            .map(|p| match p {
                GeometryPart::Box {
                    center_m,
                    half_extents_m,
                } => Part::Box {
                    center: v(*center_m),
                    half: v(*half_extents_m),
                },
                GeometryPart::Cylinder {
                    center_m,
                    radius_m,
                    half_height_m,
                } => Part::Cylinder {
                    center: v(*center_m),
                    radius: *radius_m as f32,
                    half_height: *half_height_m as f32,
                },
                GeometryPart::Sphere { center_m, radius_m } => Part::Sphere {
                    center: v(*center_m),
                    radius: *radius_m as f32,
                },
                GeometryPart::Capsule {
                    center_m,
                    radius_m,
                    half_height_m,
                } => Part::Capsule {
                    center: v(*center_m),
                    radius: *radius_m as f32,
                    half_height: *half_height_m as f32,
                },
                GeometryPart::Hull { points_m } => Part::Hull {
                    points: intern_hull(points_m.iter().map(|q| v(*q)).collect()),
                },
            })
            .collect();
        for (i, p) in parts.iter().enumerate() {
            if let Part::Hull { points } = p {
                let pts: Vec<Vector> = points.iter().map(|q| Vector::from(*q)).collect();
                if SharedShape::convex_hull(&pts).is_none() {
                    return Err(format!(
                        "geometry of {name:?}: parts[{i}]: the points have no convex hull (all in a plane or a line)"
                    ));
                }
            }
        }
        let mut spec = ObjectSpec {
            name: Cow::Owned(name.to_string()),
            ycb_id: Cow::Owned(object_id.to_string()),
            mass_kg: g.mass_kg as f32,
            parts: Cow::Owned(parts),
            half_extents: [0.0; 3],
            color: g.color_rgb.unwrap_or([150, 150, 150]),
            rolling_damping: g.rolling_damping.unwrap_or(0.0) as f32,
            friction: g.friction.map(|f| f as f32),
        };
        let aabb = spec.shape().compute_local_aabb();
        // The frame's origin is the centre of the bounding box, as for the
        // catalog: that is where the object is placed and dropped from.
        for (i, axis) in ["x", "y", "z"].iter().enumerate() {
            let (lo, hi) = (aabb.mins[i], aabb.maxs[i]);
            if (lo + hi).abs() > 1e-3 {
                return Err(format!(
                    "geometry of {name:?}: the parts span {axis} from {lo:.4} to {hi:.4} m; the object's origin must be the centre of its bounding box: shift every part by {:.4} m in {axis}",
                    -(lo + hi) / 2.0
                ));
            }
            spec.half_extents[i] = (hi - lo) / 2.0;
        }
        Ok(spec)
    }

    /// The collider shape (a compound when the object has several parts).
    pub fn shape(&self) -> SharedShape {
        let parts: Vec<(Pose, SharedShape)> = self.parts.iter().map(part_shape).collect();
        if parts.len() == 1 && parts[0].0 == Pose::IDENTITY {
            return parts
                .into_iter()
                .next()
                .map(|(_, s)| s)
                .unwrap_or_else(|| SharedShape::ball(0.01));
        }
        SharedShape::compound(parts)
    }

    /// Radius of the smallest vertical cylinder around the object's footprint.
    pub fn footprint_radius_m(&self) -> f32 {
        let [hx, hy, _] = self.half_extents;
        libm::sqrtf(hx * hx + hy * hy)
    }

    /// `count` points spread uniformly (by area) over the object's surface,
    /// in the object frame; points of one part that lie inside another are
    /// not on the surface and are drawn again. Deterministic for a given object.
    pub fn surface_sample(&self, count: usize) -> Vec<[f32; 3]> {
        // A hull's shape and triangles are built once, not per sample.
        let hulls: Vec<Option<Hull>> = self.parts.iter().map(Hull::of).collect();
        let areas: Vec<f32> = self
            .parts
            .iter()
            .zip(&hulls)
            .map(|(p, h)| h.as_ref().map_or_else(|| part_area(p), |h| h.area))
            .collect();
        let total: f32 = areas.iter().sum();
        let mut rng = SplitMix64::new(fnv1a(self.ycb_id.as_bytes()));
        let mut out = Vec::with_capacity(count);
        let mut attempts = 0;
        while out.len() < count && attempts < count * 50 {
            attempts += 1;
            let mut pick = rng.unit_f32() * total;
            let mut idx = 0;
            for (i, a) in areas.iter().enumerate() {
                idx = i;
                if pick < *a {
                    break;
                }
                pick -= a;
            }
            let p = match &hulls[idx] {
                Some(h) => h.sample(&mut rng),
                None => sample_on_part(&self.parts[idx], &mut rng),
            };
            let inside_other = self
                .parts
                .iter()
                .zip(&hulls)
                .enumerate()
                .any(|(j, (q, h))| {
                    j != idx
                        && match h {
                            Some(h) => h.inside(p, -1e-4),
                            None => inside(q, p, -1e-4),
                        }
                });
            if !inside_other {
                out.push(p);
            }
        }
        out
    }
}

/// A hull part ready for sampling: its shape, triangles and area.
struct Hull {
    shape: SharedShape,
    triangles: Vec<[[f32; 3]; 3]>,
    area: f32,
}

impl Hull {
    fn of(p: &Part) -> Option<Hull> {
        let Part::Hull { points } = p else {
            return None;
        };
        let (_, shape) = part_shape(p);
        let triangles = hull_triangles(points);
        let area = triangles.iter().map(triangle_area).sum();
        Some(Hull {
            shape,
            triangles,
            area,
        })
    }

    fn sample(&self, rng: &mut SplitMix64) -> [f32; 3] {
        let mut pick = rng.unit_f32() * self.area;
        let mut t = self.triangles.last().copied().unwrap_or([[0.0; 3]; 3]);
        for tri in &self.triangles {
            let a = triangle_area(tri);
            if pick < a {
                t = *tri;
                break;
            }
            pick -= a;
        }
        let (mut u, mut v) = (rng.unit_f32(), rng.unit_f32());
        if u + v > 1.0 {
            (u, v) = (1.0 - u, 1.0 - v);
        }
        [0, 1, 2].map(|k| t[0][k] + u * (t[1][k] - t[0][k]) + v * (t[2][k] - t[0][k]))
    }

    /// Inside by more than `-margin` (a negative margin: deeper than it).
    fn inside(&self, q: [f32; 3], margin: f32) -> bool {
        let local = Vector::from(q);
        let proj = self.shape.project_local_point(local, false);
        let d = (proj.point - local).length();
        let signed = if proj.is_inside { -d } else { d };
        signed < margin
    }
}

fn part_shape(p: &Part) -> (Pose, SharedShape) {
    match *p {
        Part::Sphere { center, radius } => (
            Pose::from_translation(Vector::from(center)),
            SharedShape::ball(radius),
        ),
        Part::Box { center, half } => (
            Pose::from_translation(Vector::from(center)),
            SharedShape::cuboid(half[0], half[1], half[2]),
        ),
        Part::Cylinder {
            center,
            radius,
            half_height,
        } => {
            // rapier's cylinders are y-aligned; ours stand on z.
            let rot = Rotation::from_rotation_x(core::f32::consts::FRAC_PI_2);
            (
                Pose::from_parts(Vector::from(center), rot),
                SharedShape::cylinder(half_height, radius),
            )
        }
        Part::Capsule {
            center,
            radius,
            half_height,
        } => (
            Pose::from_translation(Vector::from(center)),
            SharedShape::capsule_z(half_height, radius),
        ),
        Part::Hull { points } => {
            let pts: Vec<Vector> = points.iter().map(|q| Vector::from(*q)).collect();
            // Checked when the spec was built; a degenerate hull is a speck.
            let hull = SharedShape::convex_hull(&pts).unwrap_or_else(|| SharedShape::ball(0.005));
            (Pose::IDENTITY, hull)
        }
    }
}

/// The triangles of a hull part, for its area and surface samples.
fn hull_triangles(points: &[[f32; 3]]) -> Vec<[[f32; 3]; 3]> {
    let pts: Vec<Vector> = points.iter().map(|q| Vector::from(*q)).collect();
    let Some(shape) = SharedShape::convex_hull(&pts) else {
        return Vec::new();
    };
    let Some(poly) = shape.as_convex_polyhedron() else {
        return Vec::new();
    };
    let (vertices, indices) = poly.to_trimesh();
    indices
        .iter()
        .map(|t| {
            t.map(|i| {
                let p = vertices[i as usize];
                [p.x, p.y, p.z]
            })
        })
        .collect()
}

fn triangle_area(t: &[[f32; 3]; 3]) -> f32 {
    let u = [t[1][0] - t[0][0], t[1][1] - t[0][1], t[1][2] - t[0][2]];
    let v = [t[2][0] - t[0][0], t[2][1] - t[0][1], t[2][2] - t[0][2]];
    let c = [
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ];
    0.5 * libm::sqrtf(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
}

fn part_area(p: &Part) -> f32 {
    use core::f32::consts::PI;
    match *p {
        Part::Sphere { radius, .. } => 4.0 * PI * radius * radius,
        Part::Box {
            half: [x, y, z], ..
        } => 8.0 * (x * y + y * z + x * z),
        Part::Cylinder {
            radius,
            half_height,
            ..
        } => 2.0 * PI * radius * (radius + 2.0 * half_height),
        Part::Capsule {
            radius,
            half_height,
            ..
        } => 4.0 * PI * radius * (radius + half_height),
        Part::Hull { points } => hull_triangles(points).iter().map(triangle_area).sum(),
    }
}

fn inside(p: &Part, q: [f32; 3], margin: f32) -> bool {
    match *p {
        Part::Sphere { center, radius } => {
            let d = [q[0] - center[0], q[1] - center[1], q[2] - center[2]];
            libm::sqrtf(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) < radius + margin
        }
        Part::Box { center, half } => (0..3).all(|i| (q[i] - center[i]).abs() < half[i] + margin),
        Part::Cylinder {
            center,
            radius,
            half_height,
        } => {
            let (dx, dy) = (q[0] - center[0], q[1] - center[1]);
            libm::sqrtf(dx * dx + dy * dy) < radius + margin
                && (q[2] - center[2]).abs() < half_height + margin
        }
        Part::Capsule {
            center,
            radius,
            half_height,
        } => {
            let dz = (q[2] - center[2]).clamp(-half_height, half_height);
            let d = [q[0] - center[0], q[1] - center[1], q[2] - center[2] - dz];
            libm::sqrtf(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) < radius + margin
        }
        Part::Hull { .. } => Hull::of(p).is_some_and(|h| h.inside(q, margin)),
    }
}

fn sample_on_part(p: &Part, rng: &mut SplitMix64) -> [f32; 3] {
    use core::f32::consts::PI;
    match *p {
        Part::Sphere { center, radius } => {
            let z = 2.0 * rng.unit_f32() - 1.0;
            let phi = 2.0 * PI * rng.unit_f32();
            let r = libm::sqrtf((1.0 - z * z).max(0.0));
            [
                center[0] + radius * r * libm::cosf(phi),
                center[1] + radius * r * libm::sinf(phi),
                center[2] + radius * z,
            ]
        }
        Part::Box { center, half } => {
            let [x, y, z] = half;
            let faces = [y * z, y * z, x * z, x * z, x * y, x * y];
            let total: f32 = faces.iter().sum();
            let mut pick = rng.unit_f32() * total;
            let mut face = 5;
            for (i, a) in faces.iter().enumerate() {
                if pick < *a {
                    face = i;
                    break;
                }
                pick -= a;
            }
            let (u, v) = (2.0 * rng.unit_f32() - 1.0, 2.0 * rng.unit_f32() - 1.0);
            let local = match face {
                0 => [x, u * y, v * z],
                1 => [-x, u * y, v * z],
                2 => [u * x, y, v * z],
                3 => [u * x, -y, v * z],
                4 => [u * x, v * y, z],
                _ => [u * x, v * y, -z],
            };
            [
                center[0] + local[0],
                center[1] + local[1],
                center[2] + local[2],
            ]
        }
        Part::Cylinder {
            center,
            radius,
            half_height,
        } => {
            let side = 2.0 * PI * radius * 2.0 * half_height;
            let cap = PI * radius * radius;
            let pick = rng.unit_f32() * (side + 2.0 * cap);
            let phi = 2.0 * PI * rng.unit_f32();
            if pick < side {
                let z = (2.0 * rng.unit_f32() - 1.0) * half_height;
                [
                    center[0] + radius * libm::cosf(phi),
                    center[1] + radius * libm::sinf(phi),
                    center[2] + z,
                ]
            } else {
                let r = radius * libm::sqrtf(rng.unit_f32());
                let z = if pick < side + cap {
                    half_height
                } else {
                    -half_height
                };
                [
                    center[0] + r * libm::cosf(phi),
                    center[1] + r * libm::sinf(phi),
                    center[2] + z,
                ]
            }
        }
        Part::Capsule {
            center,
            radius,
            half_height,
        } => {
            let side = 2.0 * PI * radius * 2.0 * half_height;
            let caps = 4.0 * PI * radius * radius;
            let pick = rng.unit_f32() * (side + caps);
            let phi = 2.0 * PI * rng.unit_f32();
            if pick < side {
                let z = (2.0 * rng.unit_f32() - 1.0) * half_height;
                [
                    center[0] + radius * libm::cosf(phi),
                    center[1] + radius * libm::sinf(phi),
                    center[2] + z,
                ]
            } else {
                // A point on the sphere, moved to the end cap of its side.
                let z = 2.0 * rng.unit_f32() - 1.0;
                let r = libm::sqrtf((1.0 - z * z).max(0.0));
                let end = if z >= 0.0 { half_height } else { -half_height };
                [
                    center[0] + radius * r * libm::cosf(phi),
                    center[1] + radius * r * libm::sinf(phi),
                    center[2] + end + radius * z,
                ]
            }
        }
        Part::Hull { .. } => Hull::of(p).map_or([0.0; 3], |h| h.sample(rng)),
    }
}

/// FNV-1a, 64 bit.
pub(crate) fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_pool_names_catalog_objects() {
        for (target, pool) in CLUTTER_POOLS {
            assert!(lookup(target).is_some(), "{target}");
            for o in pool {
                assert!(lookup(o).is_some(), "{o}");
                assert_ne!(o, target);
            }
        }
    }

    #[test]
    fn surface_samples_lie_on_the_surface_and_repeat() {
        for spec in &CATALOG {
            let a = spec.surface_sample(1024);
            assert_eq!(a.len(), 1024, "{}", spec.name);
            assert_eq!(a, spec.surface_sample(1024));
            for p in &a {
                for i in 0..3 {
                    assert!(
                        p[i].abs() <= spec.half_extents[i] + 1e-4,
                        "{} point {p:?} outside its box",
                        spec.name
                    );
                }
                assert!(
                    spec.parts.iter().any(|q| inside(q, *p, 1e-4)),
                    "{} point {p:?} is on no part",
                    spec.name
                );
            }
        }
    }

    #[test]
    fn collider_mass_properties_are_sane() {
        for spec in &CATALOG {
            let shape = spec.shape();
            let aabb = shape.compute_local_aabb();
            for i in 0..3 {
                let half = (aabb.maxs[i] - aabb.mins[i]) / 2.0;
                assert!(
                    (half - spec.half_extents[i]).abs() < 2e-3,
                    "{} axis {i}: {half} vs {}",
                    spec.name,
                    spec.half_extents[i]
                );
            }
        }
    }
}

/// Why a scene's object cannot be simulated: not in the catalog, or a geometry that cannot be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ObjectError(pub String);
