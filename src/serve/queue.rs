//! The frame queue of the server: one place. A frame put while another waits replaces it,
//! and the one replaced is handed back to be dropped, so the frame processed next is always
//! the newest: a position is worth most when it is fresh.

use std::sync::{Condvar, Mutex};
use std::time::Duration;

/// A one-place queue where the newest item wins.
pub struct Latest<T> {
    slot: Mutex<Option<T>>,
    ready: Condvar,
}

impl<T> Default for Latest<T> {
    fn default() -> Self {
        Latest {
            slot: Mutex::new(None),
            ready: Condvar::new(),
        }
    }
}

impl<T> Latest<T> {
    /// Puts `item` in the place; returns the item it replaced, which will never be taken.
    pub fn put(&self, item: T) -> Option<T> {
        let mut slot = self.slot.lock().unwrap_or_else(|p| p.into_inner());
        let old = slot.replace(item);
        self.ready.notify_one();
        old
    }

    /// The waiting item, waiting up to `timeout` for one.
    pub fn take(&self, timeout: Duration) -> Option<T> {
        let slot = self.slot.lock().unwrap_or_else(|p| p.into_inner());
        let (mut slot, _) = self
            .ready
            .wait_timeout_while(slot, timeout, |s| s.is_none())
            .unwrap_or_else(|p| p.into_inner());
        slot.take()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_newest_item_wins() {
        let q = Latest::default();
        assert_eq!(q.put(1), None);
        assert_eq!(q.put(2), Some(1));
        assert_eq!(q.take(Duration::ZERO), Some(2));
        assert_eq!(q.take(Duration::from_millis(10)), None);
    }

    #[test]
    fn a_waiting_taker_is_woken() {
        let q = std::sync::Arc::new(Latest::default());
        let q2 = q.clone();
        let t = std::thread::spawn(move || q2.take(Duration::from_secs(10)));
        std::thread::sleep(Duration::from_millis(20));
        q.put(7);
        assert_eq!(t.join().unwrap(), Some(7));
    }
}
