//! Whether long work draws progress bars: one switch every entry point passes down.

/// Whether long-running algorithms draw indicatif progress bars (on stderr) or stay silent.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Progress {
    /// No output (tests, batch jobs).
    #[default]
    Hidden,
    /// A progress bar on stderr.
    Bar,
}

impl Progress {
    /// A bar of `len` steps titled `msg`, or a hidden one.
    pub fn bar(self, len: u64, msg: &'static str) -> indicatif::ProgressBar {
        match self {
            Progress::Hidden => indicatif::ProgressBar::hidden(),
            Progress::Bar => {
                let bar = indicatif::ProgressBar::new(len);
                if let Ok(style) = indicatif::ProgressStyle::with_template(
                    "{msg} [{elapsed_precise}] {bar:30} {pos}/{len} {per_sec}",
                ) {
                    bar.set_style(style);
                }
                bar.set_message(msg);
                bar
            }
        }
    }
}
