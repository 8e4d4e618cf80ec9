//! Recording off the control loop: a [`Recorder`] on its own thread.
//!
//! [`BackgroundRecorder::write_step`] checks the step on the caller's thread
//! (so a bad step is refused at once, as by [`Recorder::write_step`]) and
//! hands it to the writer thread; the loop pays for the check and a move,
//! not for the encoding, the compression or the sync, which overlap the
//! next step's work. A step is handed over only once every step before it
//! is in a closed chunk (and synced, with [`Durability::Step`]), so at most
//! one step is ever waiting to be written: memory stays bounded whatever
//! the disk's speed, and a killed process loses at most the step being
//! written and the one being computed. [`BackgroundRecorder::steps_flushed`]
//! counts the steps that are on disk.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, SyncSender};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

use cleartrace_schemas::{EpisodeHeader, EpisodeOutcome, StepRecord};

use crate::error::{RecordError, Result};
use crate::write::{check_version, RecordOptions, RecordSummary, Recorder, StepRules};

#[cfg(doc)]
use crate::durable::Durability;

/// Marks the calling thread as background work of a control loop: on
/// Linux it is scheduled `SCHED_BATCH`, at the same priority, so that it
/// still gets its share of the processor but does not preempt a running
/// loop the moment it is woken. Without it, on a machine whose cores are
/// all running episodes, handing a step to its writer thread let the writer
/// take the loop's core at once, and the loop waited out the step's
/// encoding (2-4 ms with two jobs on two cores). Elsewhere, and if the
/// kernel refuses, nothing changes.
pub fn background_thread() {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: `param` is a valid `sched_param` for the call's duration;
        // pid 0 is the calling thread.
        unsafe {
            libc::sched_setscheduler(0, libc::SCHED_BATCH, &param);
        }
    }
}

/// What the writer thread tells the caller.
#[derive(Default)]
struct State {
    /// Steps in closed chunks.
    flushed: u32,
    /// The writer's first error, until the caller has been given it.
    failure: Option<RecordError>,
    /// The writer stopped (it failed, or the queue was closed).
    stopped: bool,
}

#[derive(Default)]
struct Shared {
    state: Mutex<State>,
    changed: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn update(&self, f: impl FnOnce(&mut State)) {
        f(&mut self.lock());
        self.changed.notify_all();
    }
}

/// A [`Recorder`] that writes on its own thread. Call
/// [`BackgroundRecorder::finish`]; dropping it unfinished writes the step
/// handed over last and closes the file without an outcome, as dropping a
/// recorder does.
pub struct BackgroundRecorder {
    path: PathBuf,
    rules: StepRules,
    queue: Option<SyncSender<Box<StepRecord>>>,
    writer: Option<JoinHandle<Option<Recorder>>>,
    shared: Arc<Shared>,
    /// The writer's error once it was returned, so later calls say it again.
    failed: Option<String>,
}

impl BackgroundRecorder {
    /// Moves `recorder` onto a writer thread.
    pub fn new(recorder: Recorder) -> Result<BackgroundRecorder> {
        let path = recorder.path().to_path_buf();
        let rules = recorder.rules();
        let written = recorder.steps_written();
        Self::spawn(path, rules, written, move || Ok(recorder))
    }

    /// Creates the file on the writer thread, as `options.create(path,
    /// header)` does, so that the loop does not wait for it either. The
    /// header's version is checked here; an error creating the file (a
    /// missing directory, no permission) is returned by the next
    /// [`BackgroundRecorder::write_step`] or by `finish`.
    pub fn create(
        options: RecordOptions,
        path: impl AsRef<Path>,
        header: &EpisodeHeader,
    ) -> Result<BackgroundRecorder> {
        let path = path.as_ref().to_path_buf();
        check_version(&path, header)?;
        let rules = StepRules::first(&path, header);
        let (p, h) = (path.clone(), header.clone());
        Self::spawn(path, rules, 0, move || options.create(&p, &h))
    }

    fn spawn(
        path: PathBuf,
        rules: StepRules,
        written: u32,
        open: impl FnOnce() -> Result<Recorder> + Send + 'static,
    ) -> Result<BackgroundRecorder> {
        let (tx, rx) = sync_channel::<Box<StepRecord>>(1);
        let shared = Arc::new(Shared::default());
        shared.lock().flushed = written;
        let sh = shared.clone();
        let writer = std::thread::Builder::new()
            .name("cleartrace-recorder".into())
            .spawn(move || {
                background_thread();
                let fail = |err| {
                    sh.update(|s| {
                        s.failure = Some(err);
                        s.stopped = true;
                    })
                };
                let mut rec = match open() {
                    Ok(rec) => rec,
                    Err(err) => {
                        fail(err);
                        return None;
                    }
                };
                for step in rx {
                    match rec.write_step(&step) {
                        Ok(()) => sh.update(|s| s.flushed = rec.steps_written()),
                        Err(err) => {
                            fail(err);
                            return Some(rec);
                        }
                    }
                }
                sh.update(|s| s.stopped = true);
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
            shared,
            failed: None,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Steps written to closed chunks so far.
    pub fn steps_flushed(&self) -> u32 {
        self.shared.lock().flushed
    }

    /// The writer's error: the first time as it was, later by its message.
    fn failure(&mut self, state: &mut State) -> Option<RecordError> {
        if let Some(e) = state.failure.take() {
            // Kept without the path, which the later errors name themselves.
            let text = e.to_string();
            let prefix = format!("{}: ", self.path.display());
            self.failed = Some(text.strip_prefix(&prefix).unwrap_or(&text).to_string());
            return Some(e);
        }
        self.failed.as_ref().map(|m| RecordError::Invalid {
            path: self.path.clone(),
            message: format!("the recording stopped earlier: {m}"),
        })
    }

    /// Checks `step` and hands it to the writer thread once every earlier
    /// step is on disk (the writer is usually done long before: it only
    /// waits when the disk is slower than the loop). A step that breaks the
    /// rules is refused here; an error of the writer thread (a full disk,
    /// a file that cannot be created) is returned by the next call.
    pub fn write_step(&mut self, step: StepRecord) -> Result<()> {
        let shared = self.shared.clone();
        if let Some(e) = self.failure(&mut shared.lock()) {
            return Err(e);
        }
        let mut rules = self.rules.clone();
        rules.check(&step)?;
        let mut state = shared.lock();
        while state.flushed < step.step() && !state.stopped {
            state = shared
                .changed
                .wait(state)
                .unwrap_or_else(|p| p.into_inner());
        }
        if let Some(e) = self.failure(&mut state) {
            return Err(e);
        }
        drop(state);
        let queue = self.queue.as_ref().ok_or_else(|| self.finished())?;
        if queue.send(Box::new(step)).is_err() {
            // The writer stopped: it failed, and says why.
            let mut state = shared.lock();
            return Err(self.failure(&mut state).unwrap_or_else(|| self.finished()));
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

    /// Waits for the writer to write what it was handed and returns the recorder.
    fn drain(&mut self) -> Result<Recorder> {
        drop(self.queue.take());
        let writer = self.writer.take().ok_or_else(|| self.finished())?;
        let rec = writer.join().map_err(|_| RecordError::Invalid {
            path: self.path.clone(),
            message: "the writer thread panicked".into(),
        })?;
        let shared = self.shared.clone();
        let failure = self.failure(&mut shared.lock());
        match (failure, rec) {
            // The recorder reports and closes what it can when dropped.
            (Some(e), _) => Err(e),
            (None, Some(rec)) => Ok(rec),
            (None, None) => Err(self.finished()),
        }
    }

    /// Writes the step handed over last, then the outcome, and closes the
    /// file, as [`Recorder::finish`].
    pub fn finish(mut self, outcome: &EpisodeOutcome) -> Result<RecordSummary> {
        self.drain()?.finish(outcome)
    }

    /// Writes the step handed over last and closes the file without an
    /// outcome, as [`Recorder::abandon`].
    pub fn abandon(mut self) -> Result<RecordSummary> {
        self.drain()?.abandon()
    }
}

impl Drop for BackgroundRecorder {
    fn drop(&mut self) {
        if self.writer.is_some() {
            // The recorder's own drop closes the file and says so.
            // Every error of this crate names the file already.
            if let Err(e) = self.drain() {
                eprintln!("error: {e}");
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

    fn episode(steps: u32) -> (EpisodeHeader, Vec<StepRecord>, EpisodeOutcome) {
        synth::episode(&SynthSpec {
            steps,
            ..Default::default()
        })
    }

    #[test]
    fn the_same_file_as_the_recorder_writes() {
        let dir = tempfile::tempdir().unwrap();
        let (header, steps, outcome) = episode(6);
        let direct = dir.path().join("direct.mcap");
        let mut rec = RecordOptions::default().create(&direct, &header).unwrap();
        for s in &steps {
            rec.write_step(s).unwrap();
        }
        rec.finish(&outcome).unwrap();

        let threaded = dir.path().join("threaded.mcap");
        let mut bg =
            BackgroundRecorder::create(RecordOptions::default(), &threaded, &header).unwrap();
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
        let (header, steps, outcome) = episode(3);
        let path = dir.path().join("ep.mcap");
        let rec = RecordOptions::default().create(&path, &header).unwrap();
        let mut bg = BackgroundRecorder::new(rec).unwrap();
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
        let (header, steps, outcome) = episode(2);
        let path = dir.path().join("no-such-dir/ep.mcap");
        let mut bg = BackgroundRecorder::create(RecordOptions::default(), &path, &header).unwrap();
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
    fn after_a_writer_error_every_call_still_names_it() {
        let dir = tempfile::tempdir().unwrap();
        let (header, steps, _) = episode(4);
        let path = dir.path().join("gone/ep.mcap");
        let mut bg = BackgroundRecorder::create(RecordOptions::default(), &path, &header).unwrap();
        let errors: Vec<String> = steps
            .iter()
            .filter_map(|s| bg.write_step(s.clone()).err())
            .map(|e| e.to_string())
            .collect();
        // Step 0 may be handed over before the writer fails; every later
        // call names the cause.
        assert!(errors.len() >= 3, "{errors:?}");
        assert!(errors.iter().all(|e| e.contains("gone")), "{errors:?}");
    }

    #[test]
    fn a_step_is_handed_over_only_once_the_one_before_is_on_disk() {
        let dir = tempfile::tempdir().unwrap();
        let (header, steps, outcome) = episode(5);
        let path = dir.path().join("ep.mcap");
        let mut bg = BackgroundRecorder::create(RecordOptions::default(), &path, &header).unwrap();
        for (k, s) in steps.iter().enumerate() {
            bg.write_step(s.clone()).unwrap();
            // Every step before this one is in a closed chunk.
            assert!(bg.steps_flushed() >= k as u32, "step {k}");
        }
        bg.finish(&outcome).unwrap();
    }

    #[test]
    fn dropped_unfinished_it_writes_every_queued_step() {
        let dir = tempfile::tempdir().unwrap();
        let (header, steps, _) = episode(5);
        let path = dir.path().join("ep.mcap");
        let rec = RecordOptions::default().create(&path, &header).unwrap();
        let mut bg = BackgroundRecorder::new(rec).unwrap();
        for s in &steps {
            bg.write_step(s.clone()).unwrap();
        }
        drop(bg);
        let ep = read_episode(&path).unwrap();
        assert_eq!(ep.steps.len(), 5);
        assert!(ep.outcome.is_none());
    }
}
