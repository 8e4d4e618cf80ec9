//! A harness for profilers: writes, then reads, the `perf io` workload (200
//! synthetic planning steps) in a loop, with nothing else in the process.
//!
//! ```sh
//! cargo build --profile release-debug -p cleartrace-record --example profile_io
//! perf record --call-graph dwarf target/release-debug/examples/profile_io write 20
//! perf record --call-graph dwarf target/release-debug/examples/profile_io read 40
//! ```
//!
//! The timings it prints are for orientation only; `cleartrace perf io`
//! measures the same work against its peers.

use std::time::Instant;

use cleartrace_record::durable::Durability;
use cleartrace_record::synth::{self, SynthSpec};
use cleartrace_record::{read_episode, RecordOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let what = args.next().unwrap_or_else(|| "both".into());
    let rounds: u32 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(10);
    let (header, steps, outcome) = synth::episode(&SynthSpec::perf_io(200));
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("perf.mcap");
    let write = || -> Result<(), Box<dyn std::error::Error>> {
        let mut rec = RecordOptions::default()
            .durability(Durability::None)
            .create(&path, &header)?;
        for s in &steps {
            rec.write_step(s)?;
        }
        rec.finish(&outcome)?;
        Ok(())
    };
    write()?;
    if what == "write" || what == "both" {
        let t = Instant::now();
        for _ in 0..rounds {
            write()?;
        }
        let s = t.elapsed().as_secs_f64() / f64::from(rounds);
        println!("write: {:.0} steps/s", steps.len() as f64 / s);
    }
    if what == "read" || what == "both" {
        let t = Instant::now();
        for _ in 0..rounds {
            let ep = read_episode(&path)?;
            assert_eq!(ep.steps.len(), steps.len());
        }
        let s = t.elapsed().as_secs_f64() / f64::from(rounds);
        println!("read: {:.0} steps/s", steps.len() as f64 / s);
    }
    Ok(())
}
