//! Progress reporting without a terminal dependency: long library calls take a
//! [`Progress`]; the command line passes a progress bar, other callers [`Quiet`].

/// Receives the progress of a long operation. Calls may come from several threads.
pub trait Progress: Sync {
    /// The operation has `total` steps.
    fn start(&self, _total: u64) {}
    /// A named phase of the operation begins, of `total` steps (0: not counted). Steps
    /// count from zero again.
    fn phase(&self, _name: &'static str, total: u64) {
        self.start(total);
    }
    /// `n` more steps are done.
    fn advance(&self, _n: u64) {}
    /// The operation ended.
    fn finish(&self) {}
}

/// Reports nothing.
pub struct Quiet;

impl Progress for Quiet {}
