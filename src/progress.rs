//! A progress bar on stderr: redrawn in place on a terminal, a line per tenth otherwise (logs).

use std::io::{IsTerminal, Write};
use std::time::Instant;

pub struct Bar {
    what: &'static str,
    started: Instant,
    terminal: bool,
    last_tenth: u32,
}

impl Bar {
    pub fn new(what: &'static str) -> Self {
        Self {
            what,
            started: Instant::now(),
            terminal: std::io::stderr().is_terminal(),
            last_tenth: 0,
        }
    }

    pub fn update(&mut self, done: u32, total: u32) {
        self.update_with(done, total, "");
    }

    /// The same, with `extra` after the counts ("cycles 12, review 0").
    pub fn update_with(&mut self, done: u32, total: u32, extra: &str) {
        let total = total.max(1);
        let elapsed = self.started.elapsed().as_secs_f64();
        let eta = if done > 0 {
            elapsed / done as f64 * (total - done.min(total)) as f64
        } else {
            0.0
        };
        let line = format!(
            "{} {:>5.1}% {done}/{total}  {:.2} s each, {:.0} s left{}{extra}",
            self.what,
            100.0 * done as f64 / total as f64,
            if done > 0 { elapsed / done as f64 } else { 0.0 },
            eta,
            if extra.is_empty() { "" } else { "  " }
        );
        if self.terminal {
            let width = 30;
            let filled = (width as u64 * done as u64 / total as u64) as usize;
            eprint!(
                "\r[{}{}] {line}   ",
                "#".repeat(filled),
                " ".repeat(width - filled)
            );
            let _ = std::io::stderr().flush();
        } else {
            let tenth = 10 * done / total;
            // Once per tenth (the last at 100 %), however often it is called.
            if tenth > self.last_tenth {
                self.last_tenth = tenth;
                eprintln!("{line}");
            }
        }
    }

    pub fn finish(&self) {
        if self.terminal {
            eprintln!();
        }
    }
}
