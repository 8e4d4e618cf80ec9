//! A progress line on stderr with a count, rate and ETA, drawn only when
//! stderr is a terminal (logs and CI stay clean).

use std::io::{IsTerminal, Write};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

pub struct Progress {
    label: &'static str,
    total: u64,
    done: AtomicU64,
    start: Instant,
    last_draw: Mutex<Instant>,
    enabled: bool,
}

impl Progress {
    pub fn new(label: &'static str, total: u64) -> Progress {
        Progress {
            label,
            total,
            done: AtomicU64::new(0),
            start: Instant::now(),
            last_draw: Mutex::new(Instant::now()),
            enabled: std::io::stderr().is_terminal(),
        }
    }

    pub fn inc(&self) {
        let done = self.done.fetch_add(1, Ordering::Relaxed) + 1;
        if !self.enabled {
            return;
        }
        if let Ok(mut last) = self.last_draw.lock() {
            if last.elapsed().as_millis() < 100 && done < self.total {
                return;
            }
            *last = Instant::now();
        }
        let secs = self.start.elapsed().as_secs_f64();
        let rate = done as f64 / secs.max(1e-9);
        let eta = (self.total.saturating_sub(done)) as f64 / rate.max(1e-9);
        let width = 30usize;
        let filled = (width as u64 * done / self.total.max(1)) as usize;
        let bar: String = "#".repeat(filled) + &"-".repeat(width - filled);
        let _ = write!(
            std::io::stderr(),
            "\r{} [{bar}] {done}/{} {rate:.1}/s ETA {eta:.0}s ",
            self.label,
            self.total
        );
    }

    pub fn finish(&self) {
        if self.enabled {
            let _ = writeln!(
                std::io::stderr(),
                "\r{} done in {:.1}s{}",
                self.label,
                self.start.elapsed().as_secs_f64(),
                " ".repeat(40)
            );
        }
    }
}
