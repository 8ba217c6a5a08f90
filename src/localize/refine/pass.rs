//! One refinement pass over a photo's candidate windows, as a state with named steps: what
//! was tried, the best fit, the best weak placement (for one re-centred window), the fits
//! seen (for the rival place), and why the pass stopped.

use std::time::Instant;

use super::window::WindowSource;
use super::window_fit::{Placement, WindowFit};
use super::{Attempt, RefineOptions, Refinement, Stop, Target};

/// A fit with this many times `min_inliers` is clearly beyond chance (chance fits have 6-8
/// inliers on every set measured): the candidates after it are not tried.
const CLEAR_FIT_FACTOR: usize = 2;

pub(super) struct Pass {
    t0: Instant,
    /// The candidates, then the re-centred target when there is one.
    pub(super) list: Vec<Target>,
    candidates: usize,
    next: usize,
    /// Each window tried: (lat, lon, side in metres).
    pub(super) tried: Vec<(f64, f64, f64)>,
    best: Option<Refinement>,
    best_inliers: usize,
    cached: usize,
    from_store: usize,
    stopped: Option<Stop>,
    /// The slowest window so far, ms: it predicts the next one's cost.
    window_ms: f64,
    /// The best sub-threshold placement: (inliers, where, the candidate it came from).
    near: Option<(usize, Placement, usize)>,
    recentred: bool,
    /// Every window's fit: (inliers, where it puts the photo), for the rival place.
    seen: Vec<(usize, (f64, f64))>,
}

impl Pass {
    pub(super) fn new(targets: &[Target], o: &RefineOptions) -> Pass {
        let list: Vec<Target> = targets.iter().take(o.candidates).cloned().collect();
        Pass {
            t0: Instant::now(),
            candidates: list.len(),
            list,
            next: 0,
            tried: Vec::new(),
            best: None,
            best_inliers: 0,
            cached: 0,
            from_store: 0,
            stopped: None,
            window_ms: 0.0,
            near: None,
            recentred: false,
            seen: Vec::new(),
        }
    }

    /// The index of the next target to try, if any is left. When every candidate failed,
    /// the caller may add one re-centred target from [`Self::weak_placement`] first.
    pub(super) fn next_index(&mut self) -> Option<usize> {
        (self.next < self.list.len()).then(|| {
            self.next += 1;
            self.next - 1
        })
    }

    /// Where the best weak fit put the photo, and its candidate, once: only while nothing
    /// was accepted.
    pub(super) fn weak_placement(&mut self) -> Option<(Placement, usize)> {
        self.near
            .take()
            .filter(|_| self.best.is_none())
            .map(|(_, pl, from)| (pl, from))
    }

    pub(super) fn elapsed_ms(&self) -> f64 {
        self.t0.elapsed().as_secs_f64() * 1e3
    }

    /// Whether trying one more window would overrun the time budget (the first window is
    /// always tried); marks the pass stopped when it would.
    pub(super) fn over_budget(&mut self, elapsed_ms: f64, o: &RefineOptions) -> bool {
        let over =
            !self.tried.is_empty() && o.budget_ms.is_some_and(|b| elapsed_ms + self.window_ms > b);
        if over {
            self.stopped = Some(Stop::Budget);
        }
        over
    }

    /// Target `i`'s window (at `lat`, `lon`, `side_m`) is being tried.
    pub(super) fn trying(&mut self, i: usize, lat: f64, lon: f64, side_m: f64) {
        self.tried.push((lat, lon, side_m));
        self.recentred = i >= self.candidates;
    }

    /// What target `i`'s window gave, begun at `started_ms`.
    pub(super) fn record(
        &mut self,
        i: usize,
        source: WindowSource,
        wf: WindowFit,
        started_ms: f64,
    ) {
        self.cached += usize::from(source == WindowSource::Cache);
        self.from_store += usize::from(source == WindowSource::Stored);
        if let Some(at) = wf.at {
            self.seen.push((wf.inliers, at));
        }
        if let Some(at) = wf.placement {
            if self.near.as_ref().is_none_or(|(n, _, _)| wf.inliers > *n) {
                self.near = Some((wf.inliers, at, i));
            }
        }
        self.window_ms = self.window_ms.max(self.elapsed_ms() - started_ms);
        self.best_inliers = self.best_inliers.max(wf.inliers);
        if let Some(r) = wf.refinement {
            if self.best.as_ref().is_none_or(|b| r.inliers > b.inliers) {
                self.best = Some(r);
            }
        }
    }

    /// Whether the pass is decided after target `t`: a guided window decides (the unguided
    /// ones find nothing the guide missed) once no guided one is left (rival places), and so
    /// does a clear fit.
    pub(super) fn decided(&mut self, t: &Target, o: &RefineOptions) -> bool {
        if t.guide.is_some() {
            return self.list[self.next..].iter().all(|u| u.guide.is_none());
        }
        let clear = self
            .best
            .as_ref()
            .is_some_and(|b| b.inliers >= CLEAR_FIT_FACTOR * o.min_inliers);
        if clear {
            self.stopped = Some(Stop::ClearFit);
        }
        clear
    }

    /// The attempt, its winner's rival measured against every other window's fit.
    pub(super) fn attempt(
        mut self,
        rival: impl Fn(&Refinement, &[(usize, (f64, f64))]) -> usize,
    ) -> Attempt {
        if let Some(b) = self.best.as_mut() {
            b.rival_inliers = rival(b, &self.seen);
        }
        Attempt {
            windows: self.tried.len(),
            cached_windows: self.cached,
            stored_windows: self.from_store,
            best_inliers: self.best_inliers,
            ms: self.elapsed_ms(),
            stopped: self.stopped,
            recentred: self.recentred,
            result: self.best,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::Guide;
    use super::*;

    fn target(id: i64, guide: Option<Guide>) -> Target {
        Target {
            id,
            lat: 0.0,
            lon: 0.0,
            width_m: 100.0,
            epoch: "2009".into(),
            guide,
        }
    }

    /// A guided window decides the pass, unless another place is guided after it (the
    /// places of a contest are each tried).
    #[test]
    fn a_guided_window_decides_once_no_guided_one_is_left() {
        let o = RefineOptions::default();
        let g = Some(Guide {
            heading_deg: 0.0,
            radius_m: 10.0,
            contested: true,
        });
        let contest = [target(1, g), target(2, g)];
        let mut pass = Pass::new(&contest, &o);
        let i = pass.next_index().unwrap();
        assert!(!pass.decided(&contest[i], &o));
        let i = pass.next_index().unwrap();
        assert!(pass.decided(&contest[i], &o));
        let verified = [target(1, g), target(2, None), target(3, None)];
        let mut pass = Pass::new(&verified, &o);
        let i = pass.next_index().unwrap();
        assert!(pass.decided(&verified[i], &o));
    }
}
