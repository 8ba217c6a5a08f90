//! Cooperative interruption: a front end (the CLI's Ctrl-C handler) raises the flag, and
//! long writes (build, embed, import, export) check it at their batch boundaries, commit
//! what is done, remove their temporary files and return [`Error::Interrupted`].

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

use crate::error::{Error, Result};

static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();

/// The process-wide flag, for a signal handler to set.
pub fn flag() -> Arc<AtomicBool> {
    FLAG.get_or_init(|| Arc::new(AtomicBool::new(false)))
        .clone()
}

/// Asks running work to stop at its next batch boundary.
pub fn request() {
    flag().store(true, Ordering::SeqCst);
}

/// True once an interruption was asked for.
pub fn requested() -> bool {
    FLAG.get().is_some_and(|f| f.load(Ordering::SeqCst))
}

/// `Err(Interrupted)` once an interruption was asked for.
pub fn check() -> Result<()> {
    if requested() {
        Err(Error::Interrupted)
    } else {
        Ok(())
    }
}
