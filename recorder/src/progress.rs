//! Progress bars for long work, drawn only on a terminal (indicatif hides them otherwise).

use indicatif::{ProgressBar, ProgressStyle};

/// A message counter, shown when `long` (a big file) and stderr is a terminal.
pub fn counter(what: &str, long: bool) -> ProgressBar {
    if !long {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new_spinner();
    bar.set_style(
        ProgressStyle::with_template("{spinner} {msg}: {pos} messages, {elapsed}")
            .unwrap_or_else(|_| ProgressStyle::default_spinner()),
    );
    bar.set_message(what.to_string());
    bar
}
