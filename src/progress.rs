//! Progress reporting without terminals: the library calls a [`Progress`]
//! sink; the CLI decides how (or whether) to show it. A sink may also ask
//! the work to stop ([`Progress::cancelled`]): long loops look between their
//! steps and return [`Error::Cancelled`](crate::Error::Cancelled).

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
    /// Whether the caller asks the work to stop (e.g. the user pressed
    /// Ctrl-C in an interpreter that must stay alive). Long work asks
    /// between its steps, through [`Progress::checkpoint`]; never by default.
    fn cancelled(&self) -> bool {
        false
    }
    /// `Err(Error::Cancelled)` when [`Progress::cancelled`] says so: what
    /// long loops call between their steps.
    fn checkpoint(&self) -> crate::Result<()> {
        if self.cancelled() {
            Err(crate::Error::Cancelled)
        } else {
            Ok(())
        }
    }
}

/// A [`Progress`] that shows nothing.
#[derive(Debug, Clone, Copy, Default)]
pub struct Silent;

impl Progress for Silent {
    fn begin(&self, _stage: &str, _total: u64) {}
    fn advance(&self, _steps: u64) {}
    fn end(&self) {}
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Stop;
    impl Progress for Stop {
        fn begin(&self, _stage: &str, _total: u64) {}
        fn advance(&self, _steps: u64) {}
        fn end(&self) {}
        fn cancelled(&self) -> bool {
            true
        }
    }

    #[test]
    fn a_checkpoint_fails_only_when_cancelled() {
        assert!(Silent.checkpoint().is_ok());
        assert!(matches!(Stop.checkpoint(), Err(crate::Error::Cancelled)));
    }
}
