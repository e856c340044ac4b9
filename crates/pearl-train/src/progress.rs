//! Terminal progress bar for training loops: step, loss and samples/s. Hidden when stderr is not
//! a terminal or when running under CI (`CI` set to anything but `false`/`0`).

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Whether a progress bar should be drawn in this environment.
pub fn interactive() -> bool {
    let ci = std::env::var("CI")
        .map(|v| !v.is_empty() && v != "false" && v != "0")
        .unwrap_or(false);
    !ci && std::io::stderr().is_terminal()
}

/// Progress of a training run from `start_step` to `total_steps`.
#[derive(Debug)]
pub struct TrainProgress {
    bar: ProgressBar,
    started: Instant,
    start_step: u64,
    samples: u64,
    last_rate: f64,
}

impl TrainProgress {
    /// Visible when [`interactive`], hidden otherwise.
    pub fn new(total_steps: u64, start_step: u64) -> Self {
        Self::with_visibility(total_steps, start_step, interactive())
    }

    /// A bar that never draws (tests, batch jobs).
    pub fn hidden(total_steps: u64, start_step: u64) -> Self {
        Self::with_visibility(total_steps, start_step, false)
    }

    fn with_visibility(total_steps: u64, start_step: u64, visible: bool) -> Self {
        let target = if visible {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        };
        let bar = ProgressBar::with_draw_target(Some(total_steps), target);
        let style = ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}<{eta_precise}] {bar:30.cyan/blue} step {pos}/{len} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar());
        bar.set_style(style);
        bar.set_position(start_step);
        if visible {
            bar.enable_steady_tick(Duration::from_millis(250));
        }
        Self {
            bar,
            started: Instant::now(),
            start_step,
            samples: 0,
            last_rate: 0.0,
        }
    }

    pub fn is_hidden(&self) -> bool {
        self.bar.is_hidden()
    }

    /// Record that optimizer step `step` (1-based count of completed steps) finished with `loss`
    /// on `batch_size` samples.
    pub fn update(&mut self, step: u64, loss: f64, batch_size: usize) {
        self.update_with(step, batch_size, &format!("loss {loss:.4}"));
    }

    /// [`Self::update`] for work that has no loss: `what` leads the message instead.
    pub fn update_with(&mut self, step: u64, batch_size: usize, what: &str) {
        self.samples += batch_size as u64;
        let secs = self.started.elapsed().as_secs_f64();
        self.last_rate = if secs > 0.0 {
            self.samples as f64 / secs
        } else {
            0.0
        };
        self.bar.set_position(step);
        self.bar
            .set_message(format!("{what} | {:.1} samples/s", self.last_rate));
    }

    /// Average samples per second since this bar was created.
    pub fn samples_per_sec(&self) -> f64 {
        self.last_rate
    }

    /// Steps completed since this bar was created.
    pub fn steps_done(&self) -> u64 {
        self.bar.position().saturating_sub(self.start_step)
    }

    /// Print a line above the bar (or to stderr when hidden).
    pub fn println(&self, msg: impl AsRef<str>) {
        if self.bar.is_hidden() {
            eprintln!("{}", msg.as_ref());
        } else {
            self.bar.println(msg.as_ref());
        }
    }

    pub fn finish(&self) {
        self.bar.finish();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hidden_bar_tracks_steps_and_rate() {
        let mut p = TrainProgress::hidden(100, 10);
        assert!(p.is_hidden());
        std::thread::sleep(Duration::from_millis(5));
        p.update(11, 0.5, 32);
        p.update(12, 0.4, 32);
        assert_eq!(p.steps_done(), 2);
        assert!(p.samples_per_sec() > 0.0);
        p.finish();
    }
}
