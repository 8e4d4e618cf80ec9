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

impl SimWorld {
    /// The GeoGrasp observation of the target: for each of the 18 hand
    /// keypoints, the unit vector to the nearest of the target's 1024 surface
    /// points (in the world frame); the target's height; the TCP's height and
    /// roll, pitch, yaw. `None` without a robot.
    pub fn geograsp_observation(&self) -> Option<Observation> {
        let robot = self.robot.as_ref()?;
        let target = self.target();
        let pose = self.pose(target.body);
        let cloud: Vec<Vector> = self.surfaces[0]
            .iter()
            .map(|p| pose.transform_point(*p))
            .collect();
        let keypoints = robot.keypoints(&self.phys);
        let mut values = [0.0f32; OBS_DIM];
        let mut distances_m = [0.0f32; 18];
        for (k, x) in keypoints.iter().enumerate() {
            let mut best = (f32::INFINITY, Vector::ZERO);
            for p in &cloud {
                let d = (*p - *x).length_squared();
                if d < best.0 {
                    best = (d, *p - *x);
                }
            }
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
