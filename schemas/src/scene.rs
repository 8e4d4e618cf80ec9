use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::step::Pose3;

/// A pose on the table plane: position of the object's centre and yaw about +z.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PlanarPose {
    pub x_m: f64,
    pub y_m: f64,
    pub yaw_rad: f64,
}

/// One object of a scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SceneObject {
    /// Instance name, unique in the scene, as the planner sees it (`mug`, `apple`).
    pub name: String,
    /// YCB model id, for example `025_mug`.
    pub object_id: String,
    /// Sampled planar pose (workspace frame: origin at the workspace centre on the table top).
    pub pose: PlanarPose,
    /// Full pose after settling, if the scene was settled in simulation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub settled: Option<Pose3>,
}

/// A Clutter-Bench scene: the target and its obstacles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SceneConfig {
    /// Benchmark name, `clutter-bench` for the bundled scenes.
    pub benchmark: String,
    /// Stable scene id, for example `apple-l2-03`.
    pub scene_id: String,
    pub target: SceneObject,
    pub obstacles: Vec<SceneObject>,
    /// Clutter level 1, 2 or 3 (2, 4 or 6 obstacles).
    pub level: u8,
    /// Index of the scene within its (target, level) cell, from 0.
    pub scene_index: u32,
    /// Seed the scene was sampled with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

impl SceneConfig {
    /// Every object, target first.
    pub fn objects(&self) -> impl Iterator<Item = &SceneObject> {
        std::iter::once(&self.target).chain(self.obstacles.iter())
    }
}
