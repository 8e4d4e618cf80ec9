use std::fmt;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Largest `dist_m` a push or pull may ask for.
pub const DIST_M_MAX: f64 = 0.20;
/// Largest `height_m` a lift or lower may ask for.
pub const HEIGHT_M_MAX: f64 = 0.30;

/// Side of an obstacle's centroid a push or pull approaches from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    Left,
    Center,
    Right,
}

impl Side {
    pub const ALL: [Side; 3] = [Side::Left, Side::Center, Side::Right];
    pub fn as_str(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Center => "center",
            Side::Right => "right",
        }
    }
}

/// One atomic skill call, in the planner's JSON shape: `{"action": "push", "args": {"side": "left", "dist_m": 0.05}}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(
    tag = "action",
    content = "args",
    rename_all = "snake_case",
    deny_unknown_fields
)]
pub enum Action {
    /// Push the obstacle nearest the target away from it.
    Push { side: Side, dist_m: f64 },
    /// Hook the obstacle nearest the target and drag it toward the robot base.
    Pull { side: Side, dist_m: f64 },
    /// Hover above the named object at pre-grasp height.
    MoveTo { name: String },
    /// Raise the TCP vertically.
    Lift { height_m: f64 },
    /// Lower the TCP vertically.
    Lower { height_m: f64 },
    /// Run the grasp controller on the target (the paper's `pick`).
    Grasp {},
    /// Return the arm to its home configuration.
    #[serde(rename = "initarm")]
    InitArm {},
    /// Open the hand to its home configuration.
    #[serde(rename = "inithand")]
    InitHand {},
}

/// The action name alone, for tables and feedback.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum ActionKind {
    Push,
    Pull,
    MoveTo,
    Lift,
    Lower,
    Grasp,
    #[serde(rename = "initarm")]
    InitArm,
    #[serde(rename = "inithand")]
    InitHand,
}

impl ActionKind {
    pub const ALL: [ActionKind; 8] = [
        ActionKind::Push,
        ActionKind::Pull,
        ActionKind::MoveTo,
        ActionKind::Lift,
        ActionKind::Lower,
        ActionKind::Grasp,
        ActionKind::InitArm,
        ActionKind::InitHand,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            ActionKind::Push => "push",
            ActionKind::Pull => "pull",
            ActionKind::MoveTo => "move_to",
            ActionKind::Lift => "lift",
            ActionKind::Lower => "lower",
            ActionKind::Grasp => "grasp",
            ActionKind::InitArm => "initarm",
            ActionKind::InitHand => "inithand",
        }
    }

    /// Parses a name as the planner writes it; `pick` is the paper's alias of `grasp`.
    pub fn from_name(name: &str) -> Option<ActionKind> {
        Some(match name {
            "push" => ActionKind::Push,
            "pull" => ActionKind::Pull,
            "move_to" => ActionKind::MoveTo,
            "lift" => ActionKind::Lift,
            "lower" => ActionKind::Lower,
            "grasp" | "pick" => ActionKind::Grasp,
            "initarm" => ActionKind::InitArm,
            "inithand" => ActionKind::InitHand,
            _ => return None,
        })
    }
}

impl fmt::Display for ActionKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl Action {
    pub fn kind(&self) -> ActionKind {
        match self {
            Action::Push { .. } => ActionKind::Push,
            Action::Pull { .. } => ActionKind::Pull,
            Action::MoveTo { .. } => ActionKind::MoveTo,
            Action::Lift { .. } => ActionKind::Lift,
            Action::Lower { .. } => ActionKind::Lower,
            Action::Grasp {} => ActionKind::Grasp,
            Action::InitArm {} => ActionKind::InitArm,
            Action::InitHand {} => ActionKind::InitHand,
        }
    }

    /// Checks the bounded action space; the error names the argument and its range.
    pub fn check_bounds(&self) -> Result<(), BoundsError> {
        fn in_range(name: &'static str, value: f64, max: f64) -> Result<(), BoundsError> {
            if value.is_finite() && value > 0.0 && value <= max {
                Ok(())
            } else {
                Err(BoundsError::OutOfRange { name, value, max })
            }
        }
        match self {
            Action::Push { dist_m, .. } | Action::Pull { dist_m, .. } => {
                in_range("dist_m", *dist_m, DIST_M_MAX)
            }
            Action::Lift { height_m } | Action::Lower { height_m } => {
                in_range("height_m", *height_m, HEIGHT_M_MAX)
            }
            Action::MoveTo { name } if name.is_empty() => Err(BoundsError::EmptyName),
            _ => Ok(()),
        }
    }

    /// A short human form: `push(left, 0.050)`.
    pub fn display(&self) -> String {
        match self {
            Action::Push { side, dist_m } => format!("push({}, {dist_m:.3})", side.as_str()),
            Action::Pull { side, dist_m } => format!("pull({}, {dist_m:.3})", side.as_str()),
            Action::MoveTo { name } => format!("move_to({name})"),
            Action::Lift { height_m } => format!("lift({height_m:.3})"),
            Action::Lower { height_m } => format!("lower({height_m:.3})"),
            Action::Grasp {} => "grasp()".into(),
            Action::InitArm {} => "initarm()".into(),
            Action::InitHand {} => "inithand()".into(),
        }
    }
}

/// An action outside the bounded action space.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BoundsError {
    /// A distance or height that is not in `(0, max]` (or not a number).
    #[error("{name} {value} outside (0, {max}]")]
    OutOfRange {
        name: &'static str,
        value: f64,
        max: f64,
    },
    /// `move_to` without an object name.
    #[error("name is empty")]
    EmptyName,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_use_the_planner_json_shape() {
        let a = Action::Push {
            side: Side::Left,
            dist_m: 0.05,
        };
        assert_eq!(
            serde_json::to_string(&a).unwrap(),
            r#"{"action":"push","args":{"side":"left","dist_m":0.05}}"#
        );
        assert_eq!(
            serde_json::to_string(&Action::Grasp {}).unwrap(),
            r#"{"action":"grasp","args":{}}"#
        );
        assert_eq!(
            serde_json::to_string(&Action::InitArm {}).unwrap(),
            r#"{"action":"initarm","args":{}}"#
        );
        let back: Action =
            serde_json::from_str(r#"{"action":"move_to","args":{"name":"mug"}}"#).unwrap();
        assert_eq!(back, Action::MoveTo { name: "mug".into() });
        for k in ActionKind::ALL {
            assert_eq!(ActionKind::from_name(k.as_str()), Some(k));
        }
    }

    #[test]
    fn bounds_are_checked() {
        assert!(Action::Push {
            side: Side::Left,
            dist_m: 0.2
        }
        .check_bounds()
        .is_ok());
        let e = Action::Push {
            side: Side::Left,
            dist_m: 3.0,
        }
        .check_bounds()
        .unwrap_err();
        assert_eq!(e.to_string(), "dist_m 3 outside (0, 0.2]");
        assert!(Action::Lift { height_m: 0.0 }.check_bounds().is_err());
        assert!(Action::Lift { height_m: f64::NAN }.check_bounds().is_err());
        assert!(Action::Lower { height_m: 0.31 }.check_bounds().is_err());
    }
}
