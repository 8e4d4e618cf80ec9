//! The ten YCB objects of the Clutter-Bench roster, approximated by
//! primitives with the YCB masses. Every object's frame has its origin at
//! the centre of its bounding box, z up when resting upright.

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
}

/// One catalog entry.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectSpec {
    /// The name the planner sees.
    pub name: &'static str,
    pub ycb_id: &'static str,
    pub mass_kg: f32,
    pub parts: &'static [Part],
    /// Half extents of the bounding box.
    pub half_extents: [f32; 3],
    pub color: [u8; 3],
    /// Angular damping added to the paper's 0.1 for round objects: the real
    /// YCB fruit and ball are not perfect spheres and stop rolling; a
    /// primitive sphere without it rolls off the table after any nudge.
    pub rolling_damping: f32,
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

/// The roster, in a fixed order. Sizes follow the YCB models; masses the YCB table.
pub const CATALOG: [ObjectSpec; 10] = [
    ObjectSpec {
        name: "apple",
        ycb_id: "013_apple",
        mass_kg: 0.068,
        parts: &[sphere(0.0, 0.0, 0.0, 0.0375)],
        half_extents: [0.0375; 3],
        color: [200, 30, 35],
        rolling_damping: 2.0,
    },
    ObjectSpec {
        name: "rubiks_cube",
        ycb_id: "077_rubiks_cube",
        mass_kg: 0.094,
        parts: &[cuboid(0.0, 0.0, 0.0, 0.0285, 0.0285, 0.0285)],
        half_extents: [0.0285; 3],
        color: [240, 120, 20],
        rolling_damping: 0.0,
    },
    ObjectSpec {
        name: "potted_meat_can",
        ycb_id: "010_potted_meat_can",
        mass_kg: 0.370,
        parts: &[cuboid(0.0, 0.0, 0.0, 0.0485, 0.0265, 0.0415)],
        half_extents: [0.0485, 0.0265, 0.0415],
        color: [40, 70, 170],
        rolling_damping: 0.0,
    },
    ObjectSpec {
        name: "pear",
        ycb_id: "016_pear",
        mass_kg: 0.049,
        parts: &[
            sphere(0.0, 0.0, -0.017, 0.031),
            sphere(0.0, 0.0, 0.027, 0.021),
        ],
        half_extents: [0.031, 0.031, 0.048],
        color: [170, 200, 50],
        rolling_damping: 2.0,
    },
    ObjectSpec {
        name: "mug",
        ycb_id: "025_mug",
        mass_kg: 0.118,
        parts: &[
            cylinder(-0.012, 0.0, 0.0, 0.04, 0.041),
            cuboid(0.040, 0.0, 0.0, 0.012, 0.006, 0.028),
        ],
        half_extents: [0.052, 0.04, 0.041],
        color: [230, 230, 225],
        rolling_damping: 0.0,
    },
    ObjectSpec {
        name: "lego_duplo",
        ycb_id: "073-e_lego_duplo",
        mass_kg: 0.025,
        parts: &[
            cuboid(0.0, 0.0, -0.002, 0.032, 0.016, 0.0095),
            cylinder(-0.016, 0.0, 0.0095, 0.0048, 0.0025),
            cylinder(0.016, 0.0, 0.0095, 0.0048, 0.0025),
        ],
        half_extents: [0.032, 0.016, 0.012],
        color: [30, 160, 60],
        rolling_damping: 0.0,
    },
    ObjectSpec {
        name: "mini_soccer_ball",
        ycb_id: "053_mini_soccer_ball",
        mass_kg: 0.123,
        parts: &[sphere(0.0, 0.0, 0.0, 0.07)],
        half_extents: [0.07; 3],
        color: [245, 245, 245],
        rolling_damping: 1.0,
    },
    ObjectSpec {
        name: "orange",
        ycb_id: "017_orange",
        mass_kg: 0.047,
        parts: &[sphere(0.0, 0.0, 0.0, 0.036)],
        half_extents: [0.036; 3],
        color: [250, 140, 0],
        rolling_damping: 2.0,
    },
    ObjectSpec {
        name: "foam_brick",
        ycb_id: "061_foam_brick",
        mass_kg: 0.028,
        parts: &[cuboid(0.0, 0.0, 0.0, 0.025, 0.0375, 0.025)],
        half_extents: [0.025, 0.0375, 0.025],
        color: [210, 40, 60],
        rolling_damping: 0.0,
    },
    ObjectSpec {
        name: "tuna_fish_can",
        ycb_id: "007_tuna_fish_can",
        mass_kg: 0.171,
        parts: &[cylinder(0.0, 0.0, 0.0, 0.0425, 0.0165)],
        half_extents: [0.0425, 0.0425, 0.0165],
        color: [150, 150, 160],
        rolling_damping: 0.0,
    },
];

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

impl ObjectSpec {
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
        let areas: Vec<f32> = self.parts.iter().map(part_area).collect();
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
            let p = sample_on_part(&self.parts[idx], &mut rng);
            let inside_other = self
                .parts
                .iter()
                .enumerate()
                .any(|(j, q)| j != idx && inside(q, p, -1e-4));
            if !inside_other {
                out.push(p);
            }
        }
        out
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
    }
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
