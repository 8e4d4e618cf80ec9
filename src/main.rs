//! `cleartrace`: record, replay and analyze VLM-planned grasping episodes.
//!
//! Exit codes: 0 success; 1 failure (invalid file, divergence); 2 usage or
//! input error; 3 completed with data loss (`recover` of a damaged file);
//! 4 the machine failed under the command (a full disk, an I/O error).

use std::process::ExitCode;

fn main() -> ExitCode {
    ExitCode::from(cleartrace::run_from(std::env::args_os()))
}
