//! A progress line on stderr for long work (`servo` ticks, `track` frames, `generate`
//! frames): drawn only when stderr is a terminal and at most ten times a second, erased when
//! the work ends; nothing at all when stderr is piped or `MAGSERVO_PROGRESS=0`.

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

/// One progress line (see the module docs).
#[derive(Debug)]
pub struct Progress {
    what: String,
    unit: &'static str,
    total: u64,
    started: Instant,
    last: Option<Instant>,
    on: bool,
}

impl Progress {
    /// Progress of `what` over `total` `unit`s, shown when stderr is a terminal.
    pub fn new(what: impl Into<String>, total: u64, unit: &'static str) -> Self {
        let on = std::io::stderr().is_terminal()
            && std::env::var_os("MAGSERVO_PROGRESS").is_none_or(|v| v != "0");
        Self {
            what: what.into(),
            unit,
            total,
            started: Instant::now(),
            last: None,
            on,
        }
    }

    /// `done` of the total are finished.
    pub fn set(&mut self, done: u64) {
        if !self.on {
            return;
        }
        let now = Instant::now();
        if self
            .last
            .is_some_and(|t| now - t < Duration::from_millis(100))
        {
            return;
        }
        self.last = Some(now);
        let text = line(&self.what, self.unit, done, self.total, now - self.started);
        let mut e = std::io::stderr().lock();
        // A progress line that cannot be drawn changes nothing.
        let _ = write!(e, "\r\x1b[2K{text}");
        let _ = e.flush();
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        if self.last.is_some() {
            let _ = write!(std::io::stderr().lock(), "\r\x1b[2K");
        }
    }
}

/// The text of a progress line: `what: done/total unit (p%), elapsed, remaining`.
pub fn line(what: &str, unit: &str, done: u64, total: u64, elapsed: Duration) -> String {
    let t = elapsed.as_secs_f64();
    let mut s = format!("{what}: {done}/{total} {unit}");
    if total > 0 {
        let f = (done as f64 / total as f64).min(1.0);
        s += &format!(" ({:.0}%), {t:.1} s", 100.0 * f);
        if f > 0.0 && done < total {
            s += &format!(", about {:.0} s left", t * (1.0 - f) / f);
        }
    } else {
        s += &format!(", {t:.1} s");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_line_gives_count_share_and_time_left() {
        let l = line("servo", "ticks", 400, 1600, Duration::from_secs(2));
        assert_eq!(l, "servo: 400/1600 ticks (25%), 2.0 s, about 6 s left");
        let done = line("track", "frames", 10, 10, Duration::from_millis(500));
        assert_eq!(done, "track: 10/10 frames (100%), 0.5 s");
        assert_eq!(
            line("x", "frames", 0, 0, Duration::ZERO),
            "x: 0/0 frames, 0.0 s"
        );
    }

    #[test]
    fn nothing_is_drawn_when_stderr_is_not_a_terminal() {
        // Under the test harness stderr is captured, not a terminal.
        if !std::io::stderr().is_terminal() {
            let mut p = Progress::new("t", 10, "ticks");
            p.set(5);
            assert!(p.last.is_none());
        }
    }
}
