//! The `cleartrace` command line as a library: [`run_from`] runs it on any
//! argument list (the Python package's `cleartrace` console script calls it).
//! What the command line and the Python package share is `cleartrace-api`.

mod args;
mod cli;
mod cmd;
pub mod exit;
mod progress;
mod show;

pub use cleartrace_api::error_chain;

/// Runs the command line on `args` (the program name first) and returns its
/// exit code: 0 success, 1 failure, 2 usage or input error, 3 data loss.
pub fn run_from<I, T>(args: I) -> u8
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    cli::run_from(args)
}
