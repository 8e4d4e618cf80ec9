use std::path::PathBuf;

use anyhow::Result;

use crate::exit;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The damaged episode file.
    pub input: PathBuf,
    /// Where to write the recovered episode (must differ from the input).
    #[arg(short, long)]
    pub output: PathBuf,
}

pub fn run(args: Args) -> Result<u8> {
    match cleartrace_record::recover(&args.input, &args.output) {
        Ok(r) => {
            println!(
                "{}: {} complete steps recovered to {}{}",
                args.input.display(),
                r.steps_recovered,
                r.output.display(),
                if r.outcome_recovered {
                    ", with the episode outcome"
                } else {
                    ", outcome marked interrupted"
                }
            );
            if r.lossless {
                println!("lossless");
                Ok(exit::OK)
            } else {
                for l in &r.losses {
                    println!("  lost: {l}");
                }
                Ok(exit::DATA_LOSS)
            }
        }
        Err(e @ cleartrace_record::RecordError::NotAnEpisode { .. }) => {
            eprintln!("error: {e}");
            eprintln!("nothing recovered");
            Ok(exit::FAILURE)
        }
        Err(e) => Err(e.into()),
    }
}
