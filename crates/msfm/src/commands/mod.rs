//! One module per subcommand: each turns its parsed flags ([`crate::cli`]) into library calls
//! and prints what the user asked for.

pub(crate) mod eval;
pub(crate) mod export;
pub(crate) mod inspect;
pub(crate) mod report;
pub(crate) mod sample;
pub(crate) mod serve;
pub(crate) mod sim;
pub(crate) mod study;
pub(crate) mod train;

use indicatif::{ProgressBar, ProgressStyle};
use msfm_train::TrainObserver;

/// Training progress on stderr: updates done of all, the latest losses, elapsed and left.
pub(crate) struct Bar(ProgressBar);

impl Bar {
    pub(crate) fn new() -> Self {
        let bar = ProgressBar::new(0);
        let style =
            ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {msg}  [{elapsed} < {eta}]")
                .unwrap_or_else(|_| ProgressStyle::default_bar());
        bar.set_style(style);
        Self(bar)
    }

    /// Removes the bar, so that what follows starts on a clean line.
    pub(crate) fn finish(&self) {
        self.0.finish_and_clear();
    }
}

impl TrainObserver for Bar {
    fn step(&mut self, step: usize, total: usize, summary: &str) {
        self.0.set_length(total as u64);
        self.0.set_position(step as u64);
        self.0.set_message(summary.to_string());
    }
}
