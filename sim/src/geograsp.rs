//! The GeoGrasp observation (59 values, as the paper defines it) and the
//! MLP policy runner (59 -> 256 -> 256 -> 256 -> 19, relative joint targets
//! scaled by 0.05 rad per step) with weights from a safetensors file.

use std::collections::BTreeMap;
use std::path::Path;

use rapier3d::prelude::*;

use crate::error::{Result, SimError};
use crate::world::SimWorld;

/// Values in one observation: 18 unit vectors (54), target height, TCP height, TCP roll, pitch, yaw.
pub const OBS_DIM: usize = 59;
/// Policy outputs: 7 arm and 12 hand joint deltas in [-1, 1].
pub const ACT_DIM: usize = 19;
/// Scale of a policy output, radians per step (paper: 0.05).
pub const ACTION_SCALE_RAD: f32 = 0.05;

/// The observation and, for controllers, the distance behind each unit vector.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    pub values: [f32; OBS_DIM],
    /// Distance from each keypoint to its nearest surface point (m).
    pub distances_m: [f32; 18],
}

fn roll_pitch_yaw(q: Rotation) -> [f32; 3] {
    let (x, y, z, w) = (q.x, q.y, q.z, q.w);
    let roll = libm::atan2f(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y));
    let pitch = libm::asinf((2.0 * (w * y - z * x)).clamp(-1.0, 1.0));
    let yaw = libm::atan2f(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z));
    [roll, pitch, yaw]
}

/// A point cloud by coordinate, for the nearest-point search of the
/// observation.
struct Cloud {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
}

/// Points searched side by side: each lane keeps the first nearest of its
/// own points, a comparison and a select the compiler vectorises.
const LANES: usize = 8;

impl Cloud {
    fn new(points: impl ExactSizeIterator<Item = Vector>) -> Cloud {
        let n = points.len();
        // Indices are u32 (a surface sample has 1024 points).
        assert!(n < u32::MAX as usize, "a cloud of {n} points");
        let mut c = Cloud {
            x: Vec::with_capacity(n),
            y: Vec::with_capacity(n),
            z: Vec::with_capacity(n),
        };
        for p in points {
            c.x.push(p.x);
            c.y.push(p.y);
            c.z.push(p.z);
        }
        c
    }

    /// The squared distance from `at` to the nearest point and the vector to
    /// it; of equally near points, the first. Bit for bit what a scan of the
    /// points in order with `(p - at).length_squared()` and `<` gives,
    /// `(INFINITY, ZERO)` included when no distance is below infinity.
    fn nearest(&self, at: Vector) -> (f32, Vector) {
        let to = |i: usize| Vector::new(self.x[i] - at.x, self.y[i] - at.y, self.z[i] - at.z);
        let n = self.x.len();
        let blocks = n / LANES * LANES;
        // Indices as u32, the width of an f32, so that a lane's compare and
        // its selects fill the same vector registers.
        let (mut lane_d, mut lane_i) = ([f32::INFINITY; LANES], [u32::MAX; LANES]);
        for base in (0..blocks).step_by(LANES) {
            let (x, y, z) = (
                &self.x[base..base + LANES],
                &self.y[base..base + LANES],
                &self.z[base..base + LANES],
            );
            for l in 0..LANES {
                let (dx, dy, dz) = (x[l] - at.x, y[l] - at.y, z[l] - at.z);
                let d = dx * dx + dy * dy + dz * dz;
                if d < lane_d[l] {
                    lane_d[l] = d;
                    lane_i[l] = (base + l) as u32;
                }
            }
        }
        // The lowest distance of the lanes, and of its lanes the first point.
        let (mut best_d, mut best_i) = (f32::INFINITY, u32::MAX);
        for (d, i) in lane_d.into_iter().zip(lane_i) {
            if d < best_d || (d == best_d && i < best_i) {
                (best_d, best_i) = (d, i);
            }
        }
        for i in blocks..n {
            let d = to(i).length_squared();
            if d < best_d {
                (best_d, best_i) = (d, i as u32);
            }
        }
        if best_i == u32::MAX {
            return (f32::INFINITY, Vector::ZERO);
        }
        (best_d, to(best_i as usize))
    }
}

impl SimWorld {
    /// The GeoGrasp observation of the target: for each of the 18 hand
    /// keypoints, the unit vector to the nearest of the target's 1024 surface
    /// points (in the world frame); the target's height; the TCP's height and
    /// roll, pitch, yaw. `None` without a robot.
    pub fn geograsp_observation(&self) -> Option<Observation> {
        let robot = self.robot.as_ref()?;
        let target = self.target();
        let pose = self.pose(target.body);
        let cloud = Cloud::new(self.surfaces[0].iter().map(|p| pose.transform_point(*p)));
        let keypoints = robot.keypoints(&self.phys);
        let mut values = [0.0f32; OBS_DIM];
        let mut distances_m = [0.0f32; 18];
        for (k, x) in keypoints.iter().enumerate() {
            let best = cloud.nearest(*x);
            let dist = libm::sqrtf(best.0);
            let unit = if dist > 1e-9 {
                best.1 / dist
            } else {
                Vector::ZERO
            };
            values[k * 3..k * 3 + 3].copy_from_slice(&[unit.x, unit.y, unit.z]);
            distances_m[k] = dist;
        }
        let tcp = self
            .phys
            .bodies
            .get(robot.palm)
            .map(|b| *b.position())
            .unwrap_or(Pose::IDENTITY);
        values[54] = pose.translation.z;
        values[55] = tcp.translation.z;
        values[56..59].copy_from_slice(&roll_pitch_yaw(tcp.rotation));
        Some(Observation {
            values,
            distances_m,
        })
    }

    /// The surface sample of object `index` in its own frame (1024 points).
    pub fn surface_points(&self, index: usize) -> &[Vector] {
        &self.surfaces[index]
    }
}

/// A dense layer: `out = W x + b`, `W` row-major `[out][in]`.
#[derive(Debug, Clone, PartialEq)]
struct Layer {
    w: Vec<f32>,
    b: Vec<f32>,
    inputs: usize,
    outputs: usize,
}

/// The GeoGrasp MLP: three hidden layers of 256 with ReLU, tanh output.
#[derive(Debug, Clone, PartialEq)]
pub struct Policy {
    layers: Vec<Layer>,
}

/// Tensor names the runner expects (PyTorch `nn.Sequential` style).
pub const TENSOR_NAMES: [(&str, &str); 4] = [
    ("0.weight", "0.bias"),
    ("2.weight", "2.bias"),
    ("4.weight", "4.bias"),
    ("6.weight", "6.bias"),
];
/// Layer sizes.
pub const LAYER_SIZES: [usize; 5] = [OBS_DIM, 256, 256, 256, ACT_DIM];

impl Policy {
    /// Loads `0.weight`, `0.bias`, `2.*`, `4.*`, `6.*` (F32, little endian)
    /// from a safetensors file, checking every shape.
    pub fn load(path: &Path) -> Result<Policy> {
        let err = |m: String| SimError::File {
            path: path.to_path_buf(),
            message: m,
        };
        let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
        Policy::from_safetensors_text(&bytes).map_err(err)
    }

    /// A policy from the bytes of a safetensors file.
    pub fn from_safetensors(bytes: &[u8]) -> std::result::Result<Policy, PolicyError> {
        Self::from_safetensors_text(bytes).map_err(PolicyError)
    }

    fn from_safetensors_text(bytes: &[u8]) -> std::result::Result<Policy, String> {
        let n = u64::from_le_bytes(
            bytes
                .get(..8)
                .ok_or("shorter than a safetensors header")?
                .try_into()
                .map_err(|_| "bad header")?,
        );
        let n = usize::try_from(n).map_err(|_| "header length does not fit")?;
        let header_end = 8usize
            .checked_add(n)
            .filter(|&e| e <= bytes.len())
            .ok_or("header length points past the end of the file")?;
        let header: BTreeMap<String, serde_json::Value> =
            serde_json::from_slice(&bytes[8..header_end])
                .map_err(|e| format!("header is not JSON: {e}"))?;
        let data = &bytes[header_end..];
        let tensor = |name: &str, shape: &[usize]| -> std::result::Result<Vec<f32>, String> {
            let t = header
                .get(name)
                .ok_or_else(|| format!("no tensor {name:?}"))?;
            if t["dtype"] != "F32" {
                return Err(format!("tensor {name:?} is {}, expected F32", t["dtype"]));
            }
            let got: Vec<usize> = t["shape"]
                .as_array()
                .ok_or("shape")?
                .iter()
                .filter_map(|v| v.as_u64().map(|x| x as usize))
                .collect();
            if got != shape {
                return Err(format!(
                    "tensor {name:?} has shape {got:?}, expected {shape:?}"
                ));
            }
            let off = t["data_offsets"].as_array().ok_or("data_offsets")?;
            let (a, b) = (
                off[0].as_u64().unwrap_or(u64::MAX) as usize,
                off[1].as_u64().unwrap_or(u64::MAX) as usize,
            );
            let expected = shape.iter().product::<usize>() * 4;
            if b < a || b > data.len() || b - a != expected {
                return Err(format!("tensor {name:?} has bad data offsets"));
            }
            Ok(data[a..b]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect())
        };
        let mut layers = Vec::new();
        for (i, (wn, bn)) in TENSOR_NAMES.iter().enumerate() {
            let (inputs, outputs) = (LAYER_SIZES[i], LAYER_SIZES[i + 1]);
            layers.push(Layer {
                w: tensor(wn, &[outputs, inputs])?,
                b: tensor(bn, &[outputs])?,
                inputs,
                outputs,
            });
        }
        Ok(Policy { layers })
    }

    /// The raw action in [-1, 1]^19.
    pub fn forward(&self, obs: &[f32; OBS_DIM]) -> [f32; ACT_DIM] {
        let mut x: Vec<f32> = obs.to_vec();
        let last = self.layers.len() - 1;
        for (li, l) in self.layers.iter().enumerate() {
            let mut y = l.b.clone();
            for (o, yo) in y.iter_mut().enumerate() {
                let row = &l.w[o * l.inputs..(o + 1) * l.inputs];
                *yo += row.iter().zip(&x).map(|(a, b)| a * b).sum::<f32>();
            }
            for v in &mut y {
                *v = if li == last {
                    libm::tanhf(*v)
                } else {
                    v.max(0.0)
                };
            }
            x = y;
        }
        let mut out = [0.0; ACT_DIM];
        out.copy_from_slice(&x[..ACT_DIM]);
        out
    }

    /// Relative joint targets: `q + 0.05 * action`.
    pub fn joint_targets(&self, obs: &[f32; OBS_DIM], q: &[f32; ACT_DIM]) -> [f32; ACT_DIM] {
        let a = self.forward(obs);
        let mut out = *q;
        for i in 0..ACT_DIM {
            out[i] += ACTION_SCALE_RAD * a[i];
        }
        out
    }

    pub fn layer_sizes(&self) -> Vec<(usize, usize)> {
        self.layers.iter().map(|l| (l.inputs, l.outputs)).collect()
    }
}

/// Why a policy file could not be read: the tensor or header at fault.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct PolicyError(pub String);

#[cfg(test)]
mod tests {
    use super::*;

    /// The scan the observation was defined by.
    fn nearest_by_scan(cloud: &[Vector], at: Vector) -> (f32, Vector) {
        let mut best = (f32::INFINITY, Vector::ZERO);
        for p in cloud {
            let d = (*p - at).length_squared();
            if d < best.0 {
                best = (d, *p - at);
            }
        }
        best
    }

    #[test]
    fn the_lane_search_finds_the_scans_nearest_point_bit_for_bit() {
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 40) as f32 / (1u64 << 24) as f32 * 0.2 - 0.1
        };
        let bits =
            |(d, v): (f32, Vector)| (d.to_bits(), v.x.to_bits(), v.y.to_bits(), v.z.to_bits());
        for n in [0, 1, 7, 8, 9, 100, 1024, 1031] {
            let mut points: Vec<Vector> = (0..n)
                .map(|_| Vector::new(next(), next(), next()))
                .collect();
            // Equally near points in other lanes and in the tail: the first wins.
            if n > 20 {
                points[n - 1] = points[3];
                points[17] = points[3];
                points[12] = -points[3];
            }
            let cloud = Cloud::new(points.iter().copied());
            let mut probes: Vec<Vector> = (0..50)
                .map(|_| Vector::new(next(), next(), next()))
                .collect();
            probes.push(Vector::ZERO);
            probes.push(Vector::new(f32::NAN, 0.0, 0.0));
            probes.push(Vector::new(f32::INFINITY, 0.0, 0.0));
            probes.push(Vector::new(3e19, -3e19, 3e19));
            if let Some(p) = points.get(5) {
                probes.push(*p);
            }
            for at in probes {
                assert_eq!(
                    bits(cloud.nearest(at)),
                    bits(nearest_by_scan(&points, at)),
                    "{n} points, at {at:?}"
                );
            }
        }
    }
}
