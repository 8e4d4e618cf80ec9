//! The closed loop of cleartrace: build the prompt, get a reply from a
//! response source (a VLM, the cache, the heuristic planner, a script), parse
//! it into a bounded action, run the skill in the simulation, feed the result
//! back, and record every step.
//!
//! ```no_run
//! use cleartrace_replay::{engine::{run_episode, EngineConfig}, heuristic::Heuristic};
//! use cleartrace_schemas::Method;
//!
//! let scene = cleartrace_sim::bench::read_scene("fixtures/clutter-bench/mug-l3-00.json".as_ref()).unwrap();
//! let mut planner = Heuristic::new();
//! let report = run_episode(&scene, &mut planner, &EngineConfig::new(Method::Full, "demo"), "demo.mcap".as_ref()).unwrap();
//! println!("{:?} after {} steps", report.outcome.termination, report.outcome.steps);
//! ```

pub mod branch;
pub mod compare;
pub mod engine;
pub mod heuristic;
pub mod lookahead;
pub mod planners;
pub mod prompt;
pub mod replan;
pub mod replay;
pub mod source;
pub mod vlm_planner;
