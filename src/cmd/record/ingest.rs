use std::path::PathBuf;

use anyhow::Result;
use cleartrace_record::{ingest_jsonl, IngestOptions};

use crate::exit;
use cleartrace_api::files::human_bytes;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// JSON Lines episode: a header line, one line per planning step, an
    /// outcome line (docs/FORMAT.md, schema schemas/json/cleartrace.IngestLine.json).
    pub input: PathBuf,
    /// Directory that image paths in the log are relative to. Paths may not leave it.
    #[arg(long)]
    pub images: Option<PathBuf>,
    /// Output recording.
    #[arg(short, long)]
    pub output: PathBuf,
}

pub fn run(args: Args) -> Result<u8> {
    let opts = IngestOptions {
        images_dir: args.images.clone(),
        max_line_bytes: None,
    };
    let s = ingest_jsonl(&args.input, &args.output, &opts)?;
    println!(
        "{}: {} steps, {} messages, {}",
        s.path.display(),
        s.steps,
        s.messages,
        human_bytes(s.bytes)
    );
    Ok(exit::OK)
}
