//! Progress bars on a terminal (indicatif), hidden when stderr is not a
//! terminal or with `--quiet`. With `EIGENLIGHT_TIMINGS=1` in the
//! environment each stage's wall time is printed on stderr as it ends (for
//! the benchmarks in `bench/`).

use eigenlight::progress::Progress;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::Instant;

/// A [`Progress`] that draws one bar per stage on stderr.
pub struct Bars {
    visible: bool,
    quiet: bool,
    bar: Mutex<Option<ProgressBar>>,
    /// `EIGENLIGHT_TIMINGS` set: the stage running and when it began.
    timings: Option<Mutex<Option<(String, Instant)>>>,
}

impl Bars {
    /// Bars shown only on a terminal and when not `quiet`.
    pub fn new(quiet: bool) -> Self {
        Bars {
            visible: !quiet && std::io::stderr().is_terminal(),
            quiet,
            bar: Mutex::new(None),
            timings: std::env::var_os("EIGENLIGHT_TIMINGS")
                .is_some_and(|v| v != "0")
                .then(|| Mutex::new(None)),
        }
    }
}

impl Progress for Bars {
    fn begin(&self, stage: &str, total: u64) {
        if let Some(t) = &self.timings
            && let Ok(mut t) = t.lock()
        {
            *t = Some((stage.to_string(), Instant::now()));
        }
        if !self.visible {
            return;
        }
        let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
        bar.set_style(
            ProgressStyle::with_template(
                "{msg:>24} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        bar.set_message(stage.to_string());
        if let Ok(mut b) = self.bar.lock() {
            if let Some(old) = b.take() {
                old.finish_and_clear();
            }
            *b = Some(bar);
        }
    }

    fn advance(&self, steps: u64) {
        if let Ok(b) = self.bar.lock()
            && let Some(bar) = b.as_ref()
        {
            bar.inc(steps);
        }
    }

    fn end(&self) {
        if let Some(t) = &self.timings
            && let Ok(mut t) = t.lock()
            && let Some((stage, started)) = t.take()
        {
            eprintln!("timing: {stage}: {:.2} s", started.elapsed().as_secs_f64());
        }
        if let Ok(mut b) = self.bar.lock()
            && let Some(bar) = b.take()
        {
            bar.finish_and_clear();
        }
    }

    fn note(&self, text: &str) {
        if self.quiet {
            return;
        }
        match self.bar.lock().as_deref() {
            Ok(Some(bar)) => bar.suspend(|| eprintln!("note: {text}")),
            _ => eprintln!("note: {text}"),
        }
    }
}
