//! Progress of a long command: indicatif's bar on a terminal; where the
//! output is not a terminal (a log file, CI), a plain line every few
//! seconds instead of silence; nothing with `--quiet`.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// Time between two plain progress lines: 10 s, or the seconds in
/// `LEXO_PROGRESS_SECONDS`.
fn plain_every() -> Duration {
    std::env::var("LEXO_PROGRESS_SECONDS")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .filter(|v| v.is_finite() && *v >= 0.0)
        .map_or(Duration::from_secs(10), Duration::from_secs_f64)
}

/// A progress display over `len` episodes (or other units).
pub struct Progress {
    bar: ProgressBar,
    /// When the last plain line was printed (`None`: a terminal, or quiet).
    plain: Option<Mutex<Instant>>,
    every: Duration,
    prefix: String,
    unit: &'static str,
    start: Instant,
}

impl Progress {
    /// A display of `len` episodes labelled `prefix`.
    pub fn new(len: u64, prefix: String, quiet: bool) -> Progress {
        Progress::counting(len, prefix, "episodes", quiet)
    }

    /// A display of `len` `unit`s labelled `prefix`.
    pub fn counting(len: u64, prefix: String, unit: &'static str, quiet: bool) -> Progress {
        let terminal = std::io::stderr().is_terminal();
        let bar = if quiet || !terminal {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(len)
        };
        bar.set_length(len);
        bar.set_style(
            ProgressStyle::with_template(&format!(
                "{{prefix}} [{{bar:30}}] {{pos}}/{{len}} {unit}, {{elapsed}} elapsed, ETA {{eta}} {{msg}}"
            ))
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        bar.set_prefix(prefix.clone());
        let now = Instant::now();
        Progress {
            bar,
            plain: (!quiet && !terminal).then(|| Mutex::new(now)),
            every: plain_every(),
            prefix,
            unit,
            start: now,
        }
    }

    /// Prints a plain line if one is due (or `now`).
    fn plain_line(&self, now: bool) {
        let Some(last) = &self.plain else { return };
        let Ok(mut last) = last.lock() else { return };
        if !now && last.elapsed() < self.every {
            return;
        }
        *last = Instant::now();
        let msg = self.bar.message();
        eprintln!(
            "{}: {}/{} {}, {:.0} s elapsed{}{msg}",
            self.prefix,
            self.bar.position(),
            self.bar.length().unwrap_or(0),
            self.unit,
            self.start.elapsed().as_secs_f64(),
            if msg.is_empty() { "" } else { ", " }
        );
    }

    /// One more done.
    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
        self.plain_line(false);
    }

    /// Done so far.
    pub fn set_position(&self, p: u64) {
        self.bar.set_position(p);
        self.plain_line(false);
    }

    /// The text after the counts.
    pub fn set_message(&self, m: String) {
        self.bar.set_message(m);
    }

    /// Ends the display, leaving nothing on a terminal.
    pub fn finish_and_clear(&self) {
        self.bar.finish_and_clear();
    }

    /// Ends the display with `m`.
    pub fn finish_with_message(&self, m: &'static str) {
        self.bar.set_message(m);
        self.plain_line(true);
        self.bar.finish_with_message(m);
    }

    /// Leaves the display as it is, with `m`.
    pub fn abandon_with_message(&self, m: &'static str) {
        self.bar.set_message(m);
        self.plain_line(true);
        self.bar.abandon_with_message(m);
    }

    /// Leaves the display as it is.
    pub fn abandon(&self) {
        self.bar.abandon();
    }
}
