use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// xArm7 joints, base to wrist.
pub const ARM_JOINTS: [&str; 7] = [
    "joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "joint7",
];

/// The 12 joints of an XHand-like hand.
pub const HAND_JOINTS: [&str; 12] = [
    "thumb_bend",
    "thumb_rota1",
    "thumb_rota2",
    "index_abduction",
    "index_joint1",
    "index_joint2",
    "middle_joint1",
    "middle_joint2",
    "ring_joint1",
    "ring_joint2",
    "pinky_joint1",
    "pinky_joint2",
];

/// 7 arm + 12 hand joints: the length of every `q_rad` vector.
pub const NUM_JOINTS: usize = 19;

/// The robot a recording was made with; `joint_names` orders every joint vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RobotDescription {
    /// For example `xarm7+xhand`.
    pub name: String,
    /// Joint names in the order of `TrajectorySample::q_rad` (19 entries).
    pub joint_names: Vec<String>,
    /// Control-loop rate of the trajectory samples.
    pub control_rate_hz: f64,
}

impl Default for RobotDescription {
    fn default() -> Self {
        RobotDescription {
            name: "xarm7+xhand".into(),
            joint_names: ARM_JOINTS
                .iter()
                .chain(HAND_JOINTS.iter())
                .map(|s| s.to_string())
                .collect(),
            control_rate_hz: 60.0,
        }
    }
}
