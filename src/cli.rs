use std::path::PathBuf;

use clap::{Parser, Subcommand};
use cleartrace_api::error_chain;

use crate::cmd;

use crate::exit;
use crate::exit::exit_code_of;

const AFTER_HELP: &str = "\
Exit codes: 0 success; 1 failure (an invalid file, nothing recovered); 2 usage or input error; \
3 completed with data loss (recover of a damaged file); 4 the machine failed under the command \
(a full disk or quota, a file size limit, a read-only file system, an I/O error).

The episode format is described in docs/FORMAT.md.";

/// Record, replay and analyze VLM-planned dexterous grasping in clutter.
///
/// Every planning step of an episode (image, object poses, prompt, VLM reply,
/// skill trajectory, outcome) lives in one MCAP file per episode, readable by
/// Foxglove and the official MCAP libraries.
#[derive(Debug, Parser)]
#[command(name = "cleartrace", version, after_help = AFTER_HELP)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Show what episode files hold: scene, method, steps and outcome.
    ///
    /// Reads the summary and the episode index only, so its time depends on
    /// the number of files, not their size. What it reads is checked (summary
    /// CRC, statistics against the chunk index and the episode index, each
    /// chunk header, the footer); a file where these disagree, or without a
    /// summary (cut off while recording), is read in full and marked DAMAGED.
    /// It does not decompress every chunk: `cleartrace validate` is the full check.
    Inspect(cmd::inspect::Args),
    /// Check episode files: MCAP structure, schemas, every message, and the
    /// integrity rules (steps from 0 without gaps, each step complete, one outcome).
    ///
    /// Each problem starts with the rule it breaks (`[index]`, `[steps]`,
    /// `[times]`, ...: docs/FORMAT.md, "Validity") and names the step and
    /// field. Warnings do not fail a file: `[objects]` for an object the
    /// simulation cannot replay, `[fields]` for a field no schema defines.
    /// Exit 0 when every file is valid, 1 otherwise.
    Validate(cmd::validate::Args),
    /// Salvage every complete planning step of a truncated or corrupt file
    /// into a new valid file. Exit 0 lossless, 3 lossy, 1 nothing recovered.
    Recover(cmd::recover::Args),
    /// Record episodes: run the closed loop (planner, skills, physics) on
    /// scenes and write one MCAP per episode plus a run manifest.
    ///
    /// `cleartrace record --scenes fixtures/clutter-bench --method full --planner heuristic --out runs/demo`
    /// records the bundled Clutter-Bench with the offline heuristic planner.
    /// Ctrl-C finishes the episodes in flight and leaves valid files;
    /// `--resume` skips episodes already recorded and valid.
    Record(cmd::record::Args),
    /// Re-execute recorded episodes in the simulation against their own
    /// replies and name the first step where anything diverges.
    ///
    /// Exit 0 identical, 1 diverged, 2 error or an external episode that
    /// cannot be simulated (recorded by `proxy mcp`). `--check DIR` replays
    /// every episode below DIR in parallel and prints a table (the regression suite).
    Replay(cmd::replay::Args),
    /// Serve the skills to agents.
    #[command(subcommand)]
    Serve(ServeCommand),
    /// Record the user's own system at its boundaries: an OpenAI-compatible
    /// VLM record/replay server and an MCP stdio recording proxy (docs/PROXY.md).
    #[command(subcommand)]
    Proxy(ProxyCommand),
    /// Run the Clutter-Bench benchmark end to end: the three methods with the
    /// built-in heuristic planner on the bundled scenes (no network), then
    /// the Parquet dataset and the report.
    ///
    /// `cleartrace bench` records to runs/<UTC timestamp>/episodes/<method>/,
    /// exports runs/<...>/dataset/ and writes runs/<...>/report/report.html,
    /// then prints Table I. `cleartrace bench generate` regenerates the scenes.
    Bench(cmd::bench::BenchArgs),
    /// Turn recordings into answers: a Parquet dataset, reports with
    /// intervals and exact tests, and run-to-run diffs (docs/DATASET.md,
    /// docs/TAXONOMY.md).
    #[command(subcommand)]
    Analyze(AnalyzeCommand),
    /// Look at the simulation.
    #[command(subcommand)]
    Sim(SimCommand),
    /// Regenerate the bundled fixtures.
    #[command(subcommand)]
    Fixtures(FixturesCommand),
    /// Benchmarks that measure a peer in the same run and print the ratio.
    #[command(subcommand)]
    Perf(PerfCommand),
}

#[derive(Debug, Subcommand)]
pub enum AnalyzeCommand {
    /// Read episode files (in parallel) into a Parquet dataset: `episodes`
    /// and `steps` tables, zstd, hive-partitioned by run, with a root cause
    /// for every failed episode and error labels for every step.
    ///
    /// `cleartrace analyze export runs/a runs/b -o dataset/`. Unreadable
    /// files are skipped and listed; truncated files contribute their
    /// complete steps.
    Export(cmd::analyze::ExportArgs),
    /// Write report.md and a self-contained report.html (SVG charts) from a
    /// dataset: Table I, the ablation with exact tests, per-object grasp
    /// rates, root causes, step errors, cumulative success, recovery, planner cost.
    ///
    /// Also writes REPORT/episodes/: a page per episode (camera frames,
    /// actions, reasons, feedback, labels, trajectory plots) and an index by
    /// Table I cell, and puts failure examples (the frames before and after
    /// the failing step) for every root cause and step-error label in
    /// report.html (docs/REPORT.md). Run directories are exported to a
    /// temporary dataset first.
    Report(cmd::analyze::ReportArgs),
    /// Compare two datasets cell by cell (target x level x method) with exact
    /// tests, paired on scenes where both ran the same scenes, Holm-corrected.
    ///
    /// Exit 0, or 1 with --fail-on-regression when a regression is significant.
    Diff(cmd::analyze::DiffArgs),
    /// How often the root causes of a dataset agree with blind judgements
    /// (JSON Lines written from `inspect --digest`, never from the rules'
    /// output), per half (dev, held_out) and per method and level.
    ///
    /// Every labelled recording is digested again first: a recording that
    /// differs from the one judged is refused. Disagreements are listed for
    /// the dev half only, unless --show-held-out. Exit 0, 1 when a
    /// recording differs (docs/TAXONOMY.md, "How far to trust it").
    Agreement(cmd::analyze::AgreementArgs),
    /// For every failed episode of a run, the decisive step: the latest step
    /// from which some other action still succeeds (docs/COUNTERFACTUAL.md).
    ///
    /// Each failure is replayed exactly up to a step, that step's action is
    /// replaced by each alternative, and a planner carries the branch to its
    /// end; steps are searched from the last back to the first. Writes
    /// OUT/counterfactual.json, .csv and .md and the successful branches;
    /// `analyze report --counterfactual OUT/counterfactual.json` adds the
    /// tables to a report.
    Counterfactual(cmd::analyze::CounterfactualArgs),
}

#[derive(Debug, Subcommand)]
pub enum ProxyCommand {
    /// An OpenAI-compatible server (`/v1/chat/completions`, streaming and
    /// not, and `/v1/models`) that answers from a reply cache and forwards
    /// misses upstream.
    ///
    /// Point an agent at it with `OPENAI_BASE_URL=http://127.0.0.1:8011/v1`:
    /// its first run (`--miss live --upstream URL`) is recorded, and later
    /// runs with `--miss fail` are answered offline, byte for byte, with an
    /// OpenAI-style 404 naming the key for any request not seen before. The
    /// cache is the same format as `cleartrace record --cache`.
    Vlm(cmd::proxy::VlmArgs),
    /// Start an MCP server (stdio) and sit between it and its client: the
    /// traffic passes unchanged, every tools/call is recorded as a planning
    /// step. Exit: the server's exit code when it exits; 0 after Ctrl-C or
    /// SIGTERM once the file is closed; 2 when the server cannot be started.
    Mcp(cmd::proxy::McpArgs),
}

#[derive(Debug, Subcommand)]
pub enum ServeCommand {
    /// A Model Context Protocol server on stdio: observe, push, pull, move_to,
    /// lift, lower, grasp, initarm, inithand and reset as tools; every call is
    /// recorded as a planning step (docs/MCP.md).
    Mcp(cmd::serve::McpArgs),
}

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Render a scene as the front camera sees it (PNG), after letting it settle.
    View(cmd::sim::ViewArgs),
    /// Measure the simulation against the paper: isolated grasp success per
    /// target over random poses, and direct grasping (no clearing) on the
    /// Clutter-Bench scenes by level. Prints Markdown tables with Wilson intervals.
    Validate(cmd::sim::ValidateArgs),
    /// Physics steps per second and camera frame time on level-3 scenes with the robot.
    Perf(cmd::sim::PerfArgs),
}

#[derive(Debug, Subcommand)]
pub enum FixturesCommand {
    /// Write the format fixtures (synthetic episodes: success, failure, an
    /// unparsable reply, a truncated file, an ingest log) to a directory.
    Format {
        /// Output directory.
        #[arg(long, default_value = "fixtures/format")]
        out: PathBuf,
    },
    /// Record the golden episodes that `cleartrace replay --check` replays
    /// (all targets and levels, the three methods, rejected replies, fault injection).
    Episodes {
        #[arg(long, default_value = "fixtures/episodes")]
        out: PathBuf,
    },
    /// Record the episodes of the taxonomy's labelled set
    /// (`fixtures/taxonomy/labels.jsonl` judges them; docs/TAXONOMY.md).
    Taxonomy {
        #[arg(long, default_value = "fixtures/taxonomy/episodes")]
        out: PathBuf,
    },
    /// Write a synthetic dataset (drawn rows, not physics) for trying the
    /// analysis at scale; `--success-scale` below 1 makes a known regression.
    #[command(hide = true)]
    SynthDataset {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 3000)]
        episodes: u64,
        #[arg(long, default_value_t = 10)]
        mean_steps: u32,
        #[arg(long, default_value_t = 1.0)]
        success_scale: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Record a synthetic episode step by step, printing `flushed N` after
    /// each step reaches the disk (used by the crash-safety test).
    #[command(hide = true)]
    SynthRecord {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 30)]
        steps: u32,
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Pause after each step, in milliseconds.
        #[arg(long, default_value_t = 0)]
        pause_ms: u64,
    },
}

#[derive(Debug, Subcommand)]
pub enum PerfCommand {
    /// Recording and reading throughput against zstd alone and the Python mcap library.
    Io(cmd::perf::IoArgs),
    /// Export throughput, report wall time and peak memory on a synthetic
    /// corpus (100k episodes, 4M step rows), next to DuckDB running the same
    /// aggregations over the same Parquet.
    Analyze(cmd::perf::AnalyzeArgs),
}

pub fn run_from<I, T>(args: I) -> u8
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    let cli = match Cli::try_parse_from(args) {
        Ok(cli) => cli,
        Err(e) => {
            let code = if e.use_stderr() {
                exit::USAGE
            } else {
                exit::OK
            };
            let _ = e.print();
            return code;
        }
    };
    // `cleartrace inspect DIR | head -1`: end quietly when the reader goes
    // away, as other Unix tools do. The MCP server keeps writes to a closed
    // pipe as errors, so that it can still finish the episode it records.
    if !matches!(cli.command, Command::Serve(_)) {
        restore_default_sigpipe();
    }
    if matches!(
        cli.command,
        Command::Analyze(AnalyzeCommand::Report(_) | AnalyzeCommand::Diff(_))
    ) {
        one_malloc_arena();
    }
    let result = match cli.command {
        Command::Inspect(a) => cmd::inspect::run(a),
        Command::Validate(a) => cmd::validate::run(a),
        Command::Recover(a) => cmd::recover::run(a),
        Command::Record(a) => cmd::record::run(a),
        Command::Replay(a) => cmd::replay::run(a),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Analyze(AnalyzeCommand::Export(a)) => cmd::analyze::export(a),
        Command::Analyze(AnalyzeCommand::Report(a)) => cmd::analyze::report(a),
        Command::Analyze(AnalyzeCommand::Diff(a)) => cmd::analyze::diff(a),
        Command::Analyze(AnalyzeCommand::Agreement(a)) => cmd::analyze::agreement(a),
        Command::Analyze(AnalyzeCommand::Counterfactual(a)) => cmd::analyze::counterfactual(a),
        Command::Serve(ServeCommand::Mcp(a)) => cmd::serve::mcp(a),
        Command::Proxy(ProxyCommand::Vlm(a)) => cmd::proxy::vlm(a),
        Command::Proxy(ProxyCommand::Mcp(a)) => cmd::proxy::mcp(a),
        Command::Sim(SimCommand::View(a)) => cmd::sim::view(a),
        Command::Sim(SimCommand::Validate(a)) => cmd::sim::validate(a),
        Command::Sim(SimCommand::Perf(a)) => cmd::sim::perf(a),
        Command::Fixtures(FixturesCommand::Format { out }) => cmd::fixtures::run(&out),
        Command::Fixtures(FixturesCommand::Episodes { out }) => cmd::fixtures::episodes(&out),
        Command::Fixtures(FixturesCommand::Taxonomy { out }) => cmd::fixtures::taxonomy(&out),
        Command::Fixtures(FixturesCommand::SynthDataset {
            out,
            episodes,
            mean_steps,
            success_scale,
            seed,
        }) => cleartrace_analyze::synth::write_scaled(
            &out,
            episodes,
            mean_steps,
            1,
            seed,
            success_scale,
            || {},
        )
        .map(|m| {
            println!(
                "{}: {} episodes, {} steps",
                out.display(),
                m.episodes(),
                m.steps()
            );
            exit::OK
        })
        .map_err(Into::into),
        Command::Fixtures(FixturesCommand::SynthRecord {
            out,
            steps,
            seed,
            pause_ms,
        }) => cmd::fixtures::synth_record(&out, steps, seed, pause_ms),
        Command::Perf(PerfCommand::Io(a)) => cmd::perf::run_io(a),
        Command::Perf(PerfCommand::Analyze(a)) => cmd::perf::run_analyze(a),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            exit_code_of(&e)
        }
    }
}

/// Rust ignores SIGPIPE, so a write to a closed stdout is an error that
/// `println!` turns into a panic; the default action ends the process
/// silently instead (status 141 in a shell).
#[cfg(unix)]
fn restore_default_sigpipe() {
    // SAFETY: called on the main thread before any other thread exists;
    // SIG_DFL is a valid disposition for SIGPIPE.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

#[cfg(not(unix))]
fn restore_default_sigpipe() {}

/// The report's and the diff's Polars queries allocate a query's columns on
/// its worker threads and free them on others. With glibc's default of an
/// arena per thread, what one query freed stays in that thread's arena
/// while the next grows another, and the process holds about twice its
/// live heap; one arena lets each query reuse what the last freed
/// (`analyze report` on 100k episodes: 290-296 MB resident at its peak
/// against 371-399 MB, in the same time; docs/PERFORMANCE.md). A
/// `MALLOC_ARENA_MAX` in the environment is left to glibc.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn one_malloc_arena() {
    if std::env::var_os("MALLOC_ARENA_MAX").is_none() {
        // SAFETY: called on the main thread before any other thread exists;
        // M_ARENA_MAX takes any positive count.
        unsafe {
            libc::mallopt(libc::M_ARENA_MAX, 1);
        }
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn one_malloc_arena() {}
