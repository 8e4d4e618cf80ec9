//! Recording off the control loop: a [`Recorder`] on its own thread.
//!
//! [`BackgroundRecorder::write_step`] checks the step on the caller's thread
//! (so a bad step is refused at once, as by [`Recorder::write_step`]) and
//! hands it to the writer thread through a bounded queue; the loop pays for
//! the check and a move, not for the encoding, the compression or the sync.
//! When the queue is full the caller waits (back-pressure), so memory stays
//! bounded whatever the disk's speed. The crash-safety guarantee is the
//! recorder's: a step counted by [`BackgroundRecorder::steps_flushed`] is
//! in a closed chunk (and synced, with [`Durability::Step`]).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use cleartrace_schemas::{EpisodeHeader, EpisodeOutcome, StepRecord};

use crate::error::{RecordError, Result};
use crate::write::{check_version, RecordOptions, RecordSummary, Recorder, StepRules};

#[cfg(doc)]
use crate::durable::Durability;

/// Steps the queue holds by default before `write_step` waits.
pub const DEFAULT_QUEUE_STEPS: usize = 4;

/// A [`Recorder`] that writes on its own thread. Call
/// [`BackgroundRecorder::finish`]; dropping it unfinished writes every queued
/// step and closes the file without an outcome, as dropping a recorder does.
pub struct BackgroundRecorder {
    path: PathBuf,
    rules: StepRules,
    queue: Option<SyncSender<Box<StepRecord>>>,
    writer: Option<JoinHandle<Option<Recorder>>>,
    flushed: Arc<AtomicU32>,
    /// The first error of the writer thread; it stops writing after it.
    failure: Arc<Mutex<Option<RecordError>>>,
}

impl BackgroundRecorder {
    /// Moves `recorder` onto a writer thread with a queue of `queue_steps`
    /// steps (at least 1).
    pub fn new(recorder: Recorder, queue_steps: usize) -> Result<BackgroundRecorder> {
        let path = recorder.path().to_path_buf();
        let rules = recorder.rules();
        let written = recorder.steps_written();
        Self::spawn(path, rules, written, queue_steps, move || Ok(recorder))
    }

    /// Creates the file on the writer thread, as `options.create(path,
    /// header)` does, so that the loop does not wait for it either. The
    /// header's version is checked here; an error creating the file (a
    /// missing directory, no permission) is returned by the first
    /// [`BackgroundRecorder::write_step`] or by `finish`.
    pub fn create(
        options: RecordOptions,
        path: impl AsRef<Path>,
        header: &EpisodeHeader,
        queue_steps: usize,
    ) -> Result<BackgroundRecorder> {
        let path = path.as_ref().to_path_buf();
        check_version(&path, header)?;
        let rules = StepRules::first(&path, header);
        let (p, h) = (path.clone(), header.clone());
        Self::spawn(path, rules, 0, queue_steps, move || options.create(&p, &h))
    }

    fn spawn(
        path: PathBuf,
        rules: StepRules,
        written: u32,
        queue_steps: usize,
        open: impl FnOnce() -> Result<Recorder> + Send + 'static,
    ) -> Result<BackgroundRecorder> {
        let (tx, rx) = sync_channel::<Box<StepRecord>>(queue_steps.max(1));
        let flushed = Arc::new(AtomicU32::new(written));
        let failure = Arc::new(Mutex::new(None));
        let (f, e) = (flushed.clone(), failure.clone());
        let fail = move |err| *e.lock().unwrap_or_else(|p| p.into_inner()) = Some(err);
        let writer = std::thread::Builder::new()
            .name("cleartrace-recorder".into())
            .spawn(move || {
                let mut rec = match open() {
                    Ok(rec) => rec,
                    Err(err) => {
                        fail(err);
                        return None;
                    }
                };
                for step in rx {
                    match rec.write_step(&step) {
                        Ok(()) => f.store(rec.steps_written(), Ordering::Release),
                        Err(err) => {
                            fail(err);
                            break;
                        }
                    }
                }
                Some(rec)
            })
            .map_err(|e| RecordError::Invalid {
                path: path.clone(),
                message: format!("cannot start the writer thread: {e}"),
            })?;
        Ok(BackgroundRecorder {
            path,
            rules,
            queue: Some(tx),
            writer: Some(writer),
            flushed,
            failure,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Steps written to closed chunks so far (the queue's are not).
    pub fn steps_flushed(&self) -> u32 {
        self.flushed.load(Ordering::Acquire)
    }

    fn take_failure(&self) -> Option<RecordError> {
        self.failure
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take()
    }

    /// Checks `step` and queues it; waits only while the queue is full. A
    /// step that breaks the rules is refused here; an error of the writer
    /// thread (a full disk) is returned by the next call.
    pub fn write_step(&mut self, step: StepRecord) -> Result<()> {
        if let Some(e) = self.take_failure() {
            return Err(e);
        }
        let mut rules = self.rules.clone();
        rules.check(&step)?;
        let queue = self.queue.as_ref().ok_or_else(|| self.finished())?;
        if queue.send(Box::new(step)).is_err() {
            // The writer stopped: it failed, and says why.
            return Err(self.take_failure().unwrap_or_else(|| self.finished()));
        }
        self.rules = rules;
        Ok(())
    }

    fn finished(&self) -> RecordError {
        RecordError::Invalid {
            path: self.path.clone(),
            message: "recorder already finished".into(),
        }
    }

    /// Waits for the queue to drain and hands back the recorder.
    fn drain(&mut self) -> Result<Recorder> {
        drop(self.queue.take());
        let writer = self.writer.take().ok_or_else(|| self.finished())?;
        let rec = writer.join().map_err(|_| RecordError::Invalid {
            path: self.path.clone(),
            message: "the writer thread panicked".into(),
        })?;
        match (self.take_failure(), rec) {
            // The recorder reports and closes what it can when dropped.
            (Some(e), _) => Err(e),
            (None, Some(rec)) => Ok(rec),
            (None, None) => Err(self.finished()),
        }
    }

    /// Writes every queued step, then the outcome, and closes the file, as
    /// [`Recorder::finish`].
    pub fn finish(mut self, outcome: &EpisodeOutcome) -> Result<RecordSummary> {
        self.drain()?.finish(outcome)
    }

    /// Writes every queued step and closes the file without an outcome, as
    /// [`Recorder::abandon`].
    pub fn abandon(mut self) -> Result<RecordSummary> {
        self.drain()?.abandon()
    }
}

impl Drop for BackgroundRecorder {
    fn drop(&mut self) {
        if self.writer.is_some() {
            // The recorder's own drop closes the file and says so.
            if let Err(e) = self.drain() {
                eprintln!("error: {}: {e}", self.path.display());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::read::read_episode;
    use crate::synth::{self, SynthSpec};
    use crate::write::RecordOptions;

    #[test]
    fn the_same_file_as_the_recorder_writes() {
        let dir = tempfile::tempdir().unwrap();
        let (header, steps, outcome) = synth::episode(&SynthSpec {
            steps: 6,
            ..Default::default()
        });
        let direct = dir.path().join("direct.mcap");
        let mut rec = RecordOptions::default().create(&direct, &header).unwrap();
        for s in &steps {
            rec.write_step(s).unwrap();
        }
        rec.finish(&outcome).unwrap();

        let threaded = dir.path().join("threaded.mcap");
        let mut bg =
            BackgroundRecorder::create(RecordOptions::default(), &threaded, &header, 2).unwrap();
        for s in &steps {
            bg.write_step(s.clone()).unwrap();
        }
        let summary = bg.finish(&outcome).unwrap();
        assert_eq!(summary.steps, 6);
        assert_eq!(
            std::fs::read(&direct).unwrap(),
            std::fs::read(&threaded).unwrap()
        );
    }

    #[test]
    fn a_bad_step_is_refused_on_the_callers_thread_and_loses_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let (header, steps, outcome) = synth::episode(&SynthSpec {
            steps: 3,
            ..Default::default()
        });
        let path = dir.path().join("ep.mcap");
        let rec = RecordOptions::default().create(&path, &header).unwrap();
        let mut bg = BackgroundRecorder::new(rec, 1).unwrap();
        bg.write_step(steps[0].clone()).unwrap();
        // Out of order: refused at once, by the same rule as the recorder's.
        let e = bg.write_step(steps[2].clone()).unwrap_err().to_string();
        assert!(e.contains("expected step 1 next"), "{e}");
        let mut bad = steps[1].clone();
        bad.trajectory.samples[0].q_rad[3] = f64::NAN;
        let e = bg.write_step(bad).unwrap_err().to_string();
        assert!(e.contains("step 1") && e.contains("q_rad"), "{e}");
        bg.write_step(steps[1].clone()).unwrap();
        bg.write_step(steps[2].clone()).unwrap();
        bg.finish(&outcome).unwrap();
        let ep = read_episode(&path).unwrap();
        assert_eq!(ep.steps, steps);
    }

    #[test]
    fn a_file_that_cannot_be_created_is_named_by_the_next_call() {
        let dir = tempfile::tempdir().unwrap();
        let (header, steps, outcome) = synth::episode(&SynthSpec {
            steps: 2,
            ..Default::default()
        });
        let path = dir.path().join("no-such-dir/ep.mcap");
        let mut bg =
            BackgroundRecorder::create(RecordOptions::default(), &path, &header, 1).unwrap();
        // The first step may be queued before the writer has failed; the
        // error comes by the next call at the latest, and from finish.
        let first = bg.write_step(steps[0].clone());
        let second = bg.write_step(steps[1].clone());
        let e = first
            .err()
            .or(second.err())
            .map(|e| e.to_string())
            .unwrap_or_else(|| bg.finish(&outcome).unwrap_err().to_string());
        assert!(e.contains("no-such-dir"), "{e}");
    }

    #[test]
    fn dropped_unfinished_it_writes_every_queued_step() {
        let dir = tempfile::tempdir().unwrap();
        let (header, steps, _) = synth::episode(&SynthSpec {
            steps: 5,
            ..Default::default()
        });
        let path = dir.path().join("ep.mcap");
        let rec = RecordOptions::default().create(&path, &header).unwrap();
        let mut bg = BackgroundRecorder::new(rec, 8).unwrap();
        for s in &steps {
            bg.write_step(s.clone()).unwrap();
        }
        drop(bg);
        let ep = read_episode(&path).unwrap();
        assert_eq!(ep.steps.len(), 5);
        assert!(ep.outcome.is_none());
    }
}
