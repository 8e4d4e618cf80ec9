//! The deterministic tabletop simulation of cleartrace: the Clutter-Bench
//! objects on a table, stepped by rapier3d with enhanced determinism.
//!
//! ```
//! use cleartrace_sim::{bench, SimParams, SimWorld};
//!
//! let scene = bench::example_scene();
//! let mut world = SimWorld::new(&scene, &SimParams::default()).unwrap();
//! let before = world.digest();
//! world.step();
//! assert_ne!(world.digest(), before);
//! ```

pub mod bench;
pub mod camera;
pub mod catalog;
mod error;
pub mod geograsp;
pub mod kinematics;
mod rng;
pub mod robot;
pub mod skills;
pub mod stroke;
mod world;

pub use error::{Result, SimError};
pub use rng::SplitMix64;
pub use robot::{Robot, RobotConfig};
pub use skills::{clearing_path, ClearingPath, SkillOutcome, SkillParams, HAND_RADIUS_M};
pub use stroke::{plan_finger_stroke, FingerStroke, Footprint, StrokeBlock};
pub use world::{SimObject, SimParams, SimWorld, Snapshot, FLOOR_Z_M, TABLE_HALF_M};
