//! Progress bars on stderr (indicatif), with a count, rate and ETA; drawn
//! only when stderr is a terminal, so logs and CI stay clean.

use std::sync::Mutex;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// One bar for one stage of work.
pub struct Progress {
    bar: ProgressBar,
    label: &'static str,
}

impl Progress {
    pub fn new(label: &'static str, total: u64) -> Progress {
        let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
        bar.set_style(
            ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {per_sec} ETA {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("#-"),
        );
        bar.set_prefix(label);
        Progress { bar, label }
    }

    pub fn inc(&self) {
        self.bar.inc(1);
    }

    pub fn finish(&self) {
        if !self.bar.is_hidden() {
            self.bar.finish_and_clear();
            eprintln!(
                "{} done in {:.1}s",
                self.label,
                self.bar.elapsed().as_secs_f64()
            );
        }
    }
}

/// The library's progress callbacks drawn as bars, one stage at a time.
#[derive(Default)]
pub struct Bars(Mutex<Option<Progress>>);

impl cleartrace_api::Progress for Bars {
    fn start(&self, label: &'static str, total: u64) {
        if let Ok(mut p) = self.0.lock() {
            *p = Some(Progress::new(label, total));
        }
    }
    fn inc(&self) {
        if let Ok(p) = self.0.lock() {
            if let Some(p) = p.as_ref() {
                p.inc();
            }
        }
    }
    fn finish(&self) {
        if let Ok(mut p) = self.0.lock() {
            if let Some(p) = p.take() {
                p.finish();
            }
        }
    }
}
