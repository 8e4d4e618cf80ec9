//! `cleartrace perf io`: recording and reading throughput, each next to a
//! peer measured in the same run (zstd alone on the same bytes, the Python
//! `mcap` library on the same messages), and `inspect` time against file size.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result};
use base64::Engine as _;
use cleartrace_record::durable::Durability;
use cleartrace_record::synth::{self, SynthSpec};
use cleartrace_record::{read_episode, read_index, RecordOptions};
use cleartrace_schemas::{trajectory_pb, StepRecord};

use crate::exit;

#[derive(Debug, clap::Args)]
pub struct IoArgs {
    /// Planning steps to record (each: a 128x128 PNG, 10 objects, 300 samples of 19 joints).
    #[arg(long, default_value_t = 200)]
    pub steps: u32,
    /// Repetitions; the best time of each side is reported.
    #[arg(long, default_value_t = 3)]
    pub repeat: u32,
    /// Python interpreter with the `mcap` package, for the peer measurement.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Total size of the large-file directory for the inspect scaling check, in MB.
    #[arg(long, default_value_t = 200)]
    pub inspect_mb: u64,
    /// Working directory (default: a temporary one).
    #[arg(long)]
    pub dir: Option<PathBuf>,
}

fn best<F: FnMut() -> Result<()>>(n: u32, mut f: F) -> Result<f64> {
    let mut best = f64::INFINITY;
    for _ in 0..n.max(1) {
        let t = Instant::now();
        f()?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(best)
}

/// The best time of each of two measurements taken in turns, one of each
/// per round, so that a busy spell of the machine falls on both.
fn alternate<A, B>(n: u32, mut a: A, mut b: B) -> Result<(f64, f64)>
where
    A: FnMut() -> Result<()>,
    B: FnMut() -> Result<()>,
{
    let (mut best_a, mut best_b) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..n.max(1) {
        best_a = best_a.min(best(1, &mut a)?);
        best_b = best_b.min(best(1, &mut b)?);
    }
    Ok((best_a, best_b))
}

fn record(
    path: &Path,
    header: &cleartrace_schemas::EpisodeHeader,
    steps: &[StepRecord],
    outcome: &cleartrace_schemas::EpisodeOutcome,
    durability: Durability,
) -> Result<u64> {
    let mut rec = RecordOptions::default()
        .durability(durability)
        .create(path, header)?;
    for s in steps {
        rec.write_step(s)?;
    }
    Ok(rec.finish(outcome)?.bytes)
}

pub fn run_io(args: IoArgs) -> Result<u8> {
    let tmp = tempfile::tempdir()?;
    let dir = args.dir.clone().unwrap_or_else(|| tmp.path().to_path_buf());
    std::fs::create_dir_all(&dir)?;
    let (header, steps, outcome) = synth::episode(&SynthSpec::perf_io(args.steps));
    let path = dir.join("perf.mcap");

    // Rust writer, without fsync (the peers do not sync either); timed
    // below, in turns with its peer.
    let mut bytes = record(&path, &header, &steps, &outcome, Durability::None)?;
    // The price of `--durability`: the same episode, synced per step and per file.
    let synced = dir.join("synced.mcap");
    let step_s = best(args.repeat, || {
        record(&synced, &header, &steps, &outcome, Durability::Step).map(|_| ())
    })?;
    let episode_s = best(args.repeat, || {
        record(&synced, &header, &steps, &outcome, Durability::Episode).map(|_| ())
    })?;

    // The messages exactly as written, for the peers.
    let file = std::fs::read(&path)?;
    let mut per_step: Vec<Vec<u8>> = Vec::new();
    let mut dump = std::io::BufWriter::new(std::fs::File::create(dir.join("messages.jsonl"))?);
    let mut payload = 0usize;
    let trajectory_json_schema = cleartrace_schemas::schema::all()
        .into_iter()
        .find(|(n, _)| *n == trajectory_pb::SCHEMA_NAME)
        .map(|(_, s)| serde_json::to_string(&s))
        .transpose()?
        .unwrap_or_default();
    for m in mcap::MessageStream::new(&file)? {
        let m = m?;
        let schema = m.channel.schema.as_ref().context("schemaless channel")?;
        payload += m.data.len();
        let step = m.sequence as usize;
        if per_step.len() <= step {
            per_step.resize(step + 1, Vec::new());
        }
        per_step[step].extend_from_slice(&m.data);
        // The Python writer peer writes every message as JSON, the protobuf
        // trajectory as the JSON trajectory of the same values.
        let (data, schema_data) = if m.channel.message_encoding == trajectory_pb::ENCODING {
            let t = trajectory_pb::decode(&m.data).map_err(anyhow::Error::msg)?;
            (serde_json::to_vec(&t)?, trajectory_json_schema.clone())
        } else {
            (
                m.data.to_vec(),
                String::from_utf8_lossy(&schema.data).into_owned(),
            )
        };
        serde_json::to_writer(
            &mut dump,
            &serde_json::json!({
                "topic": m.channel.topic, "schema": schema.name, "schema_data": schema_data,
                "log_time": m.log_time, "sequence": m.sequence,
                "data": base64::engine::general_purpose::STANDARD.encode(&data),
            }),
        )?;
        dump.write_all(b"\n")?;
    }
    dump.flush()?;
    drop(dump);

    // Peer: zstd alone, one frame per step, same level.
    let (write_s, zstd_s) = alternate(
        args.repeat,
        || {
            bytes = record(&path, &header, &steps, &outcome, Durability::None)?;
            Ok(())
        },
        || {
            let mut total = 0;
            for chunk in &per_step {
                total += zstd::bulk::compress(chunk, 3)?.len();
            }
            std::hint::black_box(total);
            Ok(())
        },
    )?;

    // Rust full read (every step message decoded into typed steps, images
    // base64-decoded; the Foxglove views are not decoded, as by every read
    // but validate's), against the floor of any read: zstd decompression
    // of the file's chunks alone, nothing parsed, with one context and one
    // buffer for all chunks as the read has.
    let chunks = compressed_chunks(&file)?;
    let mut unzstd = zstd::bulk::Decompressor::new()?;
    let mut buf = Vec::new();
    let (read_s, unzstd_s) = alternate(
        args.repeat,
        || {
            let ep = read_episode(&path)?;
            anyhow::ensure!(
                ep.steps.len() == steps.len(),
                "read back {} steps",
                ep.steps.len()
            );
            Ok(())
        },
        || {
            let mut total = 0;
            for (data, size) in &chunks {
                buf.clear();
                buf.reserve(*size);
                total += unzstd.decompress_to_buffer(data, &mut buf)?;
            }
            std::hint::black_box(total);
            Ok(())
        },
    )?;

    let mb = payload as f64 / 1e6;
    let n = steps.len() as f64;
    println!(
        "perf io: {} steps, {:.1} MB of messages, file {:.1} MB (best of {})",
        steps.len(),
        mb,
        bytes as f64 / 1e6,
        args.repeat
    );
    println!(
        "  rust write      {:>8.0} steps/s  {:>7.1} MB/s",
        n / write_s,
        mb / write_s
    );
    println!(
        "  zstd alone      {:>8.0} steps/s  {:>7.1} MB/s   write / zstd time = {:.2}x",
        n / zstd_s,
        mb / zstd_s,
        write_s / zstd_s
    );
    println!(
        "  rust read       {:>8.0} steps/s  {:>7.1} MB/s",
        n / read_s,
        mb / read_s
    );
    println!(
        "  zstd decompress {:>8.0} steps/s  {:>7.1} MB/s   read / decompression time = {:.2}x (the floor of a read: the {} chunks alone)",
        n / unzstd_s,
        mb / unzstd_s,
        read_s / unzstd_s,
        chunks.len()
    );

    println!(
        "  fsync per step  {:>8.3} ms/step (--durability step, {:.3} ms/step with episode; in {})",
        (step_s - write_s).max(0.0) / n * 1e3,
        (episode_s - write_s).max(0.0) / n * 1e3,
        dir.display()
    );

    let py = python_peer(&args.python, &dir, args.repeat);
    match py {
        Ok(p) => {
            println!(
                "  python write    {:>8.0} steps/s  {:>7.1} MB/s   rust is {:.1}x faster (python writes JSON trajectories)",
                n / p.write_s,
                mb / p.write_s,
                p.write_s / write_s
            );
            println!(
                "  python read     {:>8.0} steps/s  {:>7.1} MB/s   rust is {:.1}x faster (the same file; protobuf through mcap-protobuf-support)",
                n / p.read_s,
                mb / p.read_s,
                p.read_s / read_s
            );
            println!(
                "  python read     {:>8.0} steps/s  {:>7.1} MB/s   rust is {:.1}x faster (the same file without the views /tf, /scene, /log, as the rust read)",
                n / p.read_steps_s,
                mb / p.read_steps_s,
                p.read_steps_s / read_s
            );
            println!(
                "  python read     {:>8.0} steps/s  {:>7.1} MB/s   rust is {:.1}x faster (python's own JSON file, json.loads)",
                n / p.read_json_s,
                mb / p.read_json_s,
                p.read_json_s / read_s
            );
        }
        Err(e) => println!("  python peer     skipped: {e:#}"),
    }

    inspect_scaling(&dir, args.inspect_mb)?;
    Ok(exit::OK)
}

/// The compressed data of every zstd chunk of an MCAP file, with its
/// uncompressed size.
fn compressed_chunks(file: &[u8]) -> Result<Vec<(Vec<u8>, usize)>> {
    let mut out = Vec::new();
    for r in mcap::read::LinearReader::new(file)? {
        if let mcap::records::Record::Chunk { header, data } = r? {
            anyhow::ensure!(
                header.compression == "zstd",
                "a {:?} chunk",
                header.compression
            );
            out.push((data.into_owned(), header.uncompressed_size as usize));
        }
    }
    Ok(out)
}

/// Timings of `bench/perf_io.py`.
struct PythonPeer {
    write_s: f64,
    /// Reading the Rust-written file.
    read_s: f64,
    /// Reading the file Python wrote (JSON throughout).
    read_json_s: f64,
    /// Reading the Rust-written file without the view topics.
    read_steps_s: f64,
}

fn python_peer(python: &str, dir: &Path, repeat: u32) -> Result<PythonPeer> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/perf_io.py");
    let out = Command::new(python)
        .arg(&script)
        .arg(dir.join("messages.jsonl"))
        .arg(dir.join("perf.mcap"))
        .arg(dir.join("python.mcap"))
        .arg(repeat.to_string())
        .output()
        .with_context(|| format!("cannot run {python}"))?;
    anyhow::ensure!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr).trim()
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    Ok(PythonPeer {
        write_s: v["write_s"].as_f64().context("write_s")?,
        read_s: v["read_s"].as_f64().context("read_s")?,
        read_json_s: v["read_json_s"].as_f64().context("read_json_s")?,
        read_steps_s: v["read_steps_s"].as_f64().context("read_steps_s")?,
    })
}

/// `inspect` reads the summary and the index only: per-file time should not grow with file size.
fn inspect_scaling(dir: &Path, total_mb: u64) -> Result<()> {
    let small_dir = dir.join("inspect-small");
    let large_dir = dir.join("inspect-large");
    std::fs::create_dir_all(&small_dir)?;
    std::fs::create_dir_all(&large_dir)?;
    let files = 20u32;
    // A 300-sample step is about 0.081 MB on disk.
    let large_steps = ((total_mb as f64 / files as f64) / 0.081).ceil().max(2.0) as u32;
    let mut large_bytes = 0u64;
    for (d, n) in [(&small_dir, 1u32), (&large_dir, large_steps)] {
        let spec = SynthSpec {
            episode_id: "inspect".into(),
            steps: n,
            objects: 10,
            samples_per_step: 300,
            ..Default::default()
        };
        let (header, steps, outcome) = synth::episode(&spec);
        let first = d.join("ep-000.mcap");
        let b = record(&first, &header, &steps, &outcome, Durability::None)?;
        for i in 1..files {
            std::fs::copy(&first, d.join(format!("ep-{i:03}.mcap")))?;
        }
        if n > 1 {
            large_bytes = b * files as u64;
        }
    }
    let time_dir = |d: &Path| -> Result<f64> {
        best(3, || {
            for e in std::fs::read_dir(d)? {
                std::hint::black_box(read_index(e?.path())?);
            }
            Ok(())
        })
    };
    let small_s = time_dir(&small_dir)?;
    let large_s = time_dir(&large_dir)?;
    println!(
        "  inspect         {files} files of 1 step: {:.2} ms/file; {files} files of {large_steps} steps ({:.0} MB in all): {:.2} ms/file; ratio {:.2}x",
        small_s * 1e3 / files as f64,
        large_bytes as f64 / 1e6,
        large_s * 1e3 / files as f64,
        large_s / small_s
    );
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct AnalyzeArgs {
    /// Episodes of the synthetic dataset the report runs on.
    #[arg(long, default_value_t = 100_000)]
    pub episodes: u64,
    /// Mean planning steps per synthetic episode (100k x 40 = 4M step rows).
    #[arg(long, default_value_t = 40)]
    pub mean_steps: u32,
    /// Synthetic MCAP episodes (40 steps each) for the export throughput.
    #[arg(long, default_value_t = 200)]
    pub mcap_episodes: u32,
    /// Repetitions of the report and of the DuckDB peer; the best time is reported.
    #[arg(long, default_value_t = 3)]
    pub repeat: u32,
    /// Python interpreter with `duckdb`, for the peer measurement.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// The DuckDB peer script.
    #[arg(long, default_value = "bench/analyze_duckdb.py")]
    pub script: PathBuf,
    /// Working directory (default: a temporary one).
    #[arg(long)]
    pub dir: Option<PathBuf>,
}

/// `cleartrace perf analyze`: export throughput, report wall time and peak
/// memory on a synthetic corpus, and DuckDB running the same aggregations
/// over the same Parquet in the same run.
pub fn run_analyze(args: AnalyzeArgs) -> Result<u8> {
    use cleartrace_analyze::{dataset, query::Dataset, report::Report, taxonomy::TaxonomyConfig};
    let tmp = tempfile::tempdir()?;
    let dir = args.dir.clone().unwrap_or_else(|| tmp.path().to_path_buf());
    std::fs::create_dir_all(&dir)?;
    let jobs = cleartrace_record::parallel::jobs_or_all_cores(None);

    // 1. Export from MCAP: read, derive the rows and the taxonomy, write Parquet.
    let run_dir = dir.join("mcap-run");
    std::fs::create_dir_all(&run_dir)?;
    let mut files = Vec::new();
    for i in 0..args.mcap_episodes {
        let spec = SynthSpec {
            episode_id: format!("perf-{i:05}"),
            steps: 40,
            objects: 7,
            samples_per_step: 60,
            success: i % 3 != 0,
            invalid_reply_at: (i % 5 == 0).then_some(3),
            seed: u64::from(i),
        };
        let (h, steps, o) = synth::episode(&spec);
        let path = run_dir.join(format!("perf-{i:05}.mcap"));
        record(&path, &h, &steps, &o, Durability::None)?;
        files.push(path);
    }
    let bytes: u64 = files
        .iter()
        .filter_map(|f| std::fs::metadata(f).ok())
        .map(|m| m.len())
        .sum();
    let runs = vec![dataset::RunInput {
        name: "mcap-run".into(),
        root: run_dir.clone(),
        files,
    }];
    let t = Instant::now();
    let m = dataset::export(
        &runs,
        &dir.join("mcap-dataset"),
        &dataset::ExportOptions {
            jobs,
            taxonomy: TaxonomyConfig::default(),
            on_file: None,
        },
    )?;
    let export_s = t.elapsed().as_secs_f64();
    let export_rows = m.steps() + m.episodes();
    println!(
        "export from MCAP: {} episodes, {} step rows, {} in {:.2} s: {:.0} rows/s ({:.0} MB/s of MCAP), {jobs} threads",
        m.episodes(),
        m.steps(),
        cleartrace_api::files::human_bytes(bytes),
        export_s,
        export_rows as f64 / export_s,
        bytes as f64 / 1e6 / export_s
    );

    // 2. The large synthetic dataset, through the same Parquet writer.
    let ds_path = dir.join("dataset");
    let progress = crate::progress::Progress::new("writing synthetic dataset", args.episodes);
    let t = Instant::now();
    let m = cleartrace_analyze::synth::write(
        &ds_path,
        args.episodes,
        args.mean_steps,
        10,
        2026,
        || progress.inc(),
    )?;
    progress.finish();
    let write_s = t.elapsed().as_secs_f64();
    let parquet_bytes = dir_bytes(&ds_path);
    println!(
        "parquet write: {} episodes, {} step rows, {} in {:.2} s: {:.0} rows/s",
        m.episodes(),
        m.steps(),
        cleartrace_api::files::human_bytes(parquet_bytes),
        write_s,
        (m.steps() + m.episodes()) as f64 / write_s
    );

    // 3. The report: in process (queries and tests), and the whole CLI.
    let build_s = best(args.repeat, || {
        let ds = Dataset::open(&ds_path)?;
        Report::build(&ds)?;
        Ok(())
    })?;
    let exe = std::env::current_exe()?;
    let report_dir = dir.join("report");
    let mut peak_kb = 0u64;
    let cli_s = best(args.repeat, || {
        let out = Command::new(&exe)
            .arg("analyze")
            .arg("report")
            .arg(&ds_path)
            .arg("-o")
            .arg(&report_dir)
            .env("CLEARTRACE_PRINT_PEAK_MEMORY", "1")
            .output()?;
        anyhow::ensure!(
            out.status.success(),
            "analyze report failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let stderr = String::from_utf8_lossy(&out.stderr);
        if let Some(kb) = stderr
            .lines()
            .find_map(|l| l.strip_prefix("peak_memory_kb "))
            .and_then(|v| v.trim().parse::<u64>().ok())
        {
            peak_kb = peak_kb.max(kb);
        }
        Ok(())
    })?;
    let peak = peak_kb as f64 / 1024.0;
    println!("report: queries and tests {build_s:.2} s; `analyze report` end to end {cli_s:.2} s (goal < 5 s), peak memory {peak:.0} MB");

    // 4. The peer: DuckDB, every query of the report over the same files.
    let out = Command::new(&args.python)
        .arg(&args.script)
        .arg(&ds_path)
        .arg(args.repeat.to_string())
        .output()
        .with_context(|| format!("running {} {}", args.python, args.script.display()))?;
    if !out.status.success() {
        anyhow::bail!(
            "the DuckDB peer failed (is `duckdb` installed for {}? pip install -r interop/requirements.txt): {}",
            args.python,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let peer: serde_json::Value =
        serde_json::from_slice(&out.stdout).context("DuckDB peer output")?;
    // `seconds_all`: every query `Report::build` runs, the same work as
    // `build_s`; `seconds`: the eight aggregations of the earlier figures.
    let duck_s = peer["seconds"].as_f64().unwrap_or(f64::NAN);
    let duck_all_s = peer["seconds_all"].as_f64().unwrap_or(f64::NAN);
    println!(
        "duckdb {}: the report's queries {duck_all_s:.2} s (its eight aggregations alone {duck_s:.2} s), peak memory {:.0} MB",
        peer["duckdb"].as_str().unwrap_or("?"),
        peer["peak_rss_mb"].as_f64().unwrap_or(f64::NAN)
    );
    println!(
        "ratio: cleartrace queries / duckdb = {:.2}, the same queries on both sides ({:.2} against the eight aggregations alone; below 1 is faster than DuckDB)",
        build_s / duck_all_s,
        build_s / duck_s
    );
    Ok(exit::OK)
}

fn dir_bytes(dir: &Path) -> u64 {
    let mut total = 0;
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            total += if p.is_dir() {
                dir_bytes(&p)
            } else {
                e.metadata().map(|m| m.len()).unwrap_or(0)
            };
        }
    }
    total
}
