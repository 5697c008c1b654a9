//! A one-line progress display on stderr: redrawn in place on a terminal, a plain line every
//! 10 s in a log. Safe to call from many threads.

use std::io::{IsTerminal, Write};
use std::sync::Mutex;
use std::time::Instant;

pub struct ProgressLine {
    t0: Instant,
    tty: bool,
    last: Mutex<Option<Instant>>,
}

impl Default for ProgressLine {
    fn default() -> Self {
        ProgressLine::new()
    }
}

impl ProgressLine {
    pub fn new() -> ProgressLine {
        ProgressLine { t0: Instant::now(), tty: std::io::stderr().is_terminal(), last: Mutex::new(None) }
    }

    pub fn elapsed(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    /// Shows `done/total` of `what`, then `detail` (rates) and the time left; draws at most
    /// every 0.25 s (terminal) or 10 s (log), and always for the last item.
    pub fn update(&self, what: &str, done: usize, total: usize, detail: &str) {
        let mut last = self.last.lock().unwrap();
        let every = if self.tty { 0.25 } else { 10.0 };
        let finished = done >= total;
        if !finished && last.is_some_and(|l| l.elapsed().as_secs_f64() < every) {
            return;
        }
        *last = Some(Instant::now());
        let secs = self.elapsed().max(1e-9);
        let left = if done > 0 {
            format!("{:.0}s", secs * (total - done.min(total)) as f64 / done as f64)
        } else {
            "?".into()
        };
        let line = format!("  {what} {done}/{total}  {detail}  elapsed {secs:.0}s  left ~{left}");
        if self.tty {
            eprint!("\r{line}   {}", if finished { "\n" } else { "" });
        } else {
            eprintln!("{line}");
        }
        let _ = std::io::stderr().flush();
    }
}
