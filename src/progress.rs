//! Progress reporting without terminals: the library calls a [`Progress`]
//! sink; the CLI decides how (or whether) to show it.

/// Receives progress of long work. Implementations must be cheap and
/// thread-safe: `advance` is called from worker threads.
pub trait Progress: Sync {
    /// A new stage named `stage` with `total` steps begins.
    fn begin(&self, stage: &str, total: u64);
    /// `steps` more steps of the current stage are done.
    fn advance(&self, steps: u64);
    /// The current stage is done.
    fn end(&self);
    /// A note for the user on what was done (e.g. values clamped, a
    /// storage changed); shown by the CLI unless quiet. Ignored by default.
    fn note(&self, _text: &str) {}
}

/// A [`Progress`] that shows nothing.
#[derive(Debug, Clone, Copy, Default)]
pub struct Silent;

impl Progress for Silent {
    fn begin(&self, _stage: &str, _total: u64) {}
    fn advance(&self, _steps: u64) {}
    fn end(&self) {}
}
