//! `cleartrace`: record, replay and analyze VLM-planned grasping episodes.
//!
//! Exit codes: 0 success; 1 failure (invalid file, divergence); 2 usage or
//! input error; 3 completed with data loss (`recover` of a damaged file).

mod cli;
mod cmd;
mod files;
mod progress;

use std::process::ExitCode;

fn main() -> ExitCode {
    cli::run()
}
