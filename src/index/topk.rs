//! Top-k selection: a hit, the bounded heap of a scan's best `k`, and the merge of heaps.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use serde::Serialize;

/// One search result.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Hit {
    /// Row in the index.
    #[serde(skip)]
    pub row: usize,
    pub id: i64,
    pub score: f32,
}

impl Hit {
    /// Better hits compare greater: higher score, then lower id.
    pub(super) fn rank(&self, o: &Hit) -> Ordering {
        self.score
            .total_cmp(&o.score)
            .then_with(|| o.id.cmp(&self.id))
    }
}

/// Heap entry ordered so the *worst* kept hit is at the top of a max-heap.
pub(super) struct Worst(pub(super) Hit);

impl PartialEq for Worst {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Worst {}
impl PartialOrd for Worst {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Worst {
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.rank(&self.0)
    }
}

/// Keeps the best `k` hits seen.
pub(super) struct TopK {
    k: usize,
    pub(super) heap: BinaryHeap<Worst>,
}

impl TopK {
    pub(super) fn new(k: usize) -> Self {
        TopK {
            k,
            // Grown as hits come: a huge k costs nothing until the hits exist.
            heap: BinaryHeap::with_capacity(k.min(1024) + 1),
        }
    }

    #[inline]
    pub(super) fn push(&mut self, h: Hit) {
        if self.heap.len() < self.k {
            self.heap.push(Worst(h));
        } else if let Some(w) = self.heap.peek() {
            if h.rank(&w.0) == Ordering::Greater {
                self.heap.pop();
                self.heap.push(Worst(h));
            }
        }
    }

    /// Lowest score that can still enter (−inf while not full).
    #[inline]
    pub(super) fn floor(&self) -> f32 {
        if self.heap.len() < self.k {
            f32::NEG_INFINITY
        } else {
            self.heap
                .peek()
                .map(|w| w.0.score)
                .unwrap_or(f32::NEG_INFINITY)
        }
    }

    pub(super) fn into_sorted(self) -> Vec<Hit> {
        let mut v: Vec<Hit> = self.heap.into_iter().map(|w| w.0).collect();
        v.sort_by(|a, b| b.rank(a));
        v
    }
}

/// The best `k` of the chunks' heaps, best first.
pub(super) fn merge(k: usize, heaps: Vec<TopK>) -> Vec<Hit> {
    let mut all = TopK::new(k);
    for h in heaps {
        for w in h.heap {
            all.push(w.0);
        }
    }
    all.into_sorted()
}
