//! Tracking a flight: fixes in capture order, each searched around where the motion so far
//! predicts the UAV to be, with loss detection and global recovery.

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::{photo, Fix, LocateOptions, Locator, Prior, PriorSource, Strategy};
use crate::error::{Error, Result};
use crate::geo;

/// One frame of a flight: a photo and, optionally, its true position (from a CSV).
#[derive(Debug, Clone)]
pub struct Frame {
    pub path: PathBuf,
    pub time_s: Option<f64>,
    pub truth: Option<(f64, f64)>,
}

/// Tracking options.
#[derive(Debug, Clone)]
pub struct TrackOptions {
    pub locate: LocateOptions,
    /// Smallest neighbour window radius around the predicted position, metres (it grows with
    /// the prediction's uncertainty: 3 sigma).
    pub window_m: f64,
    /// Acceleration noise of the constant-velocity motion model, m/s^2.
    pub accel_mps2: f64,
    /// Consecutive rejected fixes after which the track counts as lost.
    pub max_misses: usize,
}

impl Default for TrackOptions {
    fn default() -> Self {
        TrackOptions {
            locate: LocateOptions::default(),
            window_m: 60.0,
            accel_mps2: 0.5,
            max_misses: 2,
        }
    }
}

/// A tracked frame.
#[derive(Debug, Clone, Serialize)]
pub struct TrackFix {
    pub frame: usize,
    pub time_s: Option<f64>,
    /// The photo's own fix (retrieval and fusion). Its `lat`/`lon`/`error_m` (and the fit's
    /// sigma) are replaced by the track's filtered estimate; the raw fix is in `measured`.
    #[serde(flatten)]
    pub fix: Fix,
    /// The retrieval fix of this photo alone: (lat, lon, 1-sigma).
    pub measured: (f64, f64, f64),
    /// The motion model's prediction for this frame.
    pub predicted: Option<(f64, f64)>,
    /// The photo's fix was rejected by the motion model (the position is the prediction).
    pub rejected: bool,
    /// The track was lost at this frame (the next frame searches globally).
    pub lost: bool,
    /// True position when the flight file gives one, and the error against it.
    pub truth: Option<(f64, f64)>,
    pub truth_error_m: Option<f64>,
}

/// 1-sigma of the unknown velocity at the start of a track, m/s.
const START_SPEED_SIGMA: f64 = 5.0;

/// A constant-velocity Kalman filter in local metres: state (x, y, vx, vy), the axes
/// independent, so each axis is a 2-state filter with covariance [[pp, pv], [pv, vv]].
#[derive(Debug, Clone, Copy)]
struct Axis {
    p: f64,
    v: f64,
    pp: f64,
    pv: f64,
    vv: f64,
}

impl Axis {
    fn new(p: f64, var: f64) -> Axis {
        Axis {
            p,
            v: 0.0,
            pp: var,
            pv: 0.0,
            vv: START_SPEED_SIGMA.powi(2),
        }
    }

    /// Predicts `dt` seconds ahead with white acceleration noise `q` (m/s^2).
    fn predict(&mut self, dt: f64, q: f64) {
        let q2 = q * q;
        self.p += self.v * dt;
        self.pp += 2.0 * dt * self.pv + dt * dt * self.vv + q2 * dt.powi(4) / 4.0;
        self.pv += dt * self.vv + q2 * dt.powi(3) / 2.0;
        self.vv += q2 * dt * dt;
    }

    /// Normalised innovation squared of measurement `z` with variance `r`.
    fn nis(&self, z: f64, r: f64) -> f64 {
        (z - self.p).powi(2) / (self.pp + r)
    }

    fn update(&mut self, z: f64, r: f64) {
        let s = self.pp + r;
        let (kp, kv) = (self.pp / s, self.pv / s);
        let nu = z - self.p;
        self.p += kp * nu;
        self.v += kv * nu;
        let (pp, pv, vv) = (self.pp, self.pv, self.vv);
        self.pp = (1.0 - kp) * pp;
        self.pv = (1.0 - kp) * pv;
        self.vv = vv - kv * pv;
    }
}

/// Reads a flight: a folder of photos (ordered by EXIF capture time, then name) or a CSV of
/// `path[,lat,lon]` lines (in file order; relative paths are relative to the CSV).
pub fn read_flight(spec: &Path) -> Result<Vec<Frame>> {
    if spec.is_dir() {
        let mut frames = Vec::new();
        let rd =
            std::fs::read_dir(spec).map_err(|e| Error::image(spec, format!("cannot list: {e}")))?;
        for e in rd.flatten() {
            let p = e.path();
            let ext = p
                .extension()
                .map(|x| x.to_string_lossy().to_ascii_lowercase())
                .unwrap_or_default();
            if !["jpg", "jpeg", "png", "tif", "tiff", "webp"].contains(&ext.as_str()) {
                continue;
            }
            let time_s = photo::read_meta_file(&p).ok().and_then(|m| m.time_s);
            frames.push(Frame {
                path: p,
                time_s,
                truth: None,
            });
        }
        frames.sort_by(|a, b| {
            a.time_s
                .unwrap_or(f64::INFINITY)
                .total_cmp(&b.time_s.unwrap_or(f64::INFINITY))
                .then_with(|| a.path.cmp(&b.path))
        });
        if frames.is_empty() {
            return Err(Error::image(spec, "holds no photos"));
        }
        return Ok(frames);
    }
    let t = crate::input::csv::Table::read(spec, &[1, 2])?;
    let mut frames = Vec::new();
    for row in &t.rows {
        if row.fields.len() == 2 {
            return Err(t.error(row, "expected path or path,lat,lon"));
        }
        t.width(row, 1, 3, "path or path,lat,lon")?;
        let truth = match row.fields.len() {
            3 => Some(t.latlon(row, 1)?),
            _ => None,
        };
        let p = t.path(row, 0);
        if !p.is_file() {
            return Err(t.error(row, format!("no such photo {}", p.display())));
        }
        let time_s = photo::read_meta_file(&p).ok().and_then(|m| m.time_s);
        frames.push(Frame {
            path: p,
            time_s,
            truth,
        });
    }
    t.unique(t.rows.iter().zip(frames.iter().map(|f| f.path.as_path())))?;
    if frames.is_empty() {
        return Err(Error::image(spec, "lists no photos"));
    }
    Ok(frames)
}

/// Normalised innovation squared above which a fix is rejected: the chi-square 99.9% point
/// for 2 degrees of freedom (the two axes).
const GATE_NIS: f64 = 13.8;
/// Smallest 1-sigma per axis a measurement is trusted with, metres.
const MIN_SIGMA_M: f64 = 0.5;
/// The window around a prediction is this many of its 1-sigma wide (at least `window_m`).
const WINDOW_SIGMAS: f64 = 3.0;
/// A frame this many seconds or more after the last one is not predicted: the motion model
/// says nothing over such a gap, and a time of 1e300 s would make every later window the
/// whole gallery. The track starts over there.
const MAX_GAP_S: f64 = 600.0;

/// The constant-velocity filter of a track, in metres around the first fix since the last
/// loss, with the time of its last update and the count of rejections in a row.
#[derive(Debug, Default)]
struct Tracker {
    state: Option<(Axis, Axis, f64)>,
    origin: Option<(f64, f64)>,
    misses: usize,
    /// Fixes the filter took since it (re)started.
    updates: usize,
}

/// The filter's state predicted to a frame's time.
#[derive(Debug, Clone, Copy)]
struct Prediction {
    x: Axis,
    y: Axis,
    lat: f64,
    lon: f64,
}

/// What the filter made of a fix.
struct Outcome {
    lat: f64,
    lon: f64,
    sigma_m: f64,
    rejected: bool,
    lost: bool,
}

fn to_latlon((la0, lo0): (f64, f64), x: f64, y: f64) -> (f64, f64) {
    (
        la0 + y / geo::metres_per_deg_lat(la0),
        lo0 + x / geo::metres_per_deg_lon(la0),
    )
}

impl Tracker {
    /// The state predicted to time `t`, if the track is running.
    fn predict(&self, t: f64, accel: f64) -> Option<Prediction> {
        let ((mut x, mut y, t0), org) = (self.state?, self.origin?);
        let dt = (t - t0).max(0.0);
        if dt >= MAX_GAP_S {
            return None;
        }
        x.predict(dt, accel);
        y.predict(dt, accel);
        let (lat, lon) = to_latlon(org, x.p, y.p);
        Some(Prediction { x, y, lat, lon })
    }

    /// Gates `fix` against the prediction and updates the filter with it when it passes
    /// (or starts the track with it); after `max_misses` rejections in a row the track is
    /// lost and starts over at the next fix.
    fn update(&mut self, fix: &Fix, t: f64, pred: Option<Prediction>, o: &TrackOptions) -> Outcome {
        let org = *self.origin.get_or_insert((fix.lat, fix.lon));
        let (my, mx) = (
            geo::metres_per_deg_lat(org.0),
            geo::metres_per_deg_lon(org.0),
        );
        let (zx, zy) = ((fix.lon - org.1) * mx, (fix.lat - org.0) * my);
        // The map's error is common to every fix of a flight: the filter weighs the fits'.
        let r = fix.accuracy.fit_sigma_m.max(MIN_SIGMA_M).powi(2);
        let (mut rejected, mut lost) = (false, false);
        match pred {
            None => {
                self.state = Some((Axis::new(zx, r), Axis::new(zy, r), t));
                self.misses = 0;
                self.updates = 1;
            }
            Some(Prediction { mut x, mut y, .. }) => {
                let nis = x.nis(zx, r) + y.nis(zy, r);
                if nis <= GATE_NIS && fix.score >= o.locate.min_score {
                    x.update(zx, r);
                    y.update(zy, r);
                    self.misses = 0;
                    self.updates += 1;
                } else {
                    rejected = true;
                    self.misses += 1;
                }
                self.state = Some((x, y, t));
                lost = self.misses >= o.max_misses;
            }
        }
        let (x, y, _) = self.state.expect("set above");
        let (lat, lon) = to_latlon(org, x.p, y.p);
        if lost {
            *self = Tracker::default();
        }
        Outcome {
            lat,
            lon,
            sigma_m: ((x.pp + y.pp) / 2.0).sqrt(),
            rejected,
            lost,
        }
    }
}

/// Tracks `frames` with the gallery behind `loc` (see [`track_with`]).
pub fn track(loc: &mut Locator, frames: &[Frame], o: &TrackOptions) -> Vec<Result<TrackFix>> {
    track_with(frames, o, |f, prior, lo| loc.locate(&f.path, prior, lo))
}

/// Tracks `frames`, locating each with `locate`; per-frame errors are returned in place so
/// one bad photo does not end the flight.
///
/// Each fix is gated against the filter's prediction (normalised innovation squared per
/// axis summed, rejected above 13.8, the chi-square 99.9% point for 2 degrees of freedom);
/// accepted fixes update the filter, rejected ones leave the prediction as the position.
/// After `max_misses` rejections in a row the track is lost and the next frame starts over
/// with a global search.
pub fn track_with(
    frames: &[Frame],
    o: &TrackOptions,
    mut locate: impl FnMut(&Frame, Option<Prior>, &LocateOptions) -> Result<Fix>,
) -> Vec<Result<TrackFix>> {
    let mut track = Track::default();
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let plan = track.plan(i, f, o);
            let fix = locate(f, plan.prior, &plan.options)?;
            Ok(track.feed(f, plan, fix, o))
        })
        .collect()
}

/// A track fed one frame at a time (a server receiving photos as they are taken): the
/// state [`track_with`] keeps between frames.
#[derive(Debug, Default)]
pub struct Track {
    tracker: Tracker,
}

/// How to locate the next frame of a [`Track`].
#[derive(Debug, Clone)]
pub struct Plan {
    /// The window around the prediction, while the track runs (None: not started or lost).
    pub prior: Option<Prior>,
    /// The options to locate with (a neighbour search while the track runs).
    pub options: LocateOptions,
    frame: usize,
    time_s: f64,
    pred: Option<Prediction>,
}

impl Track {
    /// The filter's state after the last frame fed (None before the first fix and after a
    /// loss).
    pub fn estimate(&self) -> Option<Estimate> {
        let t = &self.tracker;
        let ((x, y, time_s), origin) = (t.state?, t.origin?);
        Some(Estimate {
            x,
            y,
            origin,
            time_s,
            updates: t.updates,
        })
    }

    /// The prior and options for frame number `i` (its time is `f.time_s` when finite, else
    /// `i` s).
    pub fn plan(&self, i: usize, f: &Frame, o: &TrackOptions) -> Plan {
        let t = f.time_s.filter(|t| t.is_finite()).unwrap_or(i as f64);
        let pred = self.tracker.predict(t, o.accel_mps2);
        let mut lo = o.locate.clone();
        let prior = match pred {
            Some(p) => {
                lo.strategy = Strategy::Neighbor;
                let sd = (p.x.pp + p.y.pp).sqrt();
                Some(Prior {
                    lat: p.lat,
                    lon: p.lon,
                    radius_m: o.window_m.max(WINDOW_SIGMAS * sd),
                    source: PriorSource::Track,
                })
            }
            None => {
                lo.strategy = if lo.gps_prior {
                    Strategy::Auto
                } else {
                    Strategy::Global
                };
                None
            }
        };
        Plan {
            prior,
            options: lo,
            frame: i,
            time_s: t,
            pred,
        }
    }

    /// Feeds the fix of the frame `plan` was made for: gates it, updates the filter.
    pub fn feed(&mut self, f: &Frame, plan: Plan, fix: Fix, o: &TrackOptions) -> TrackFix {
        let measured = (fix.lat, fix.lon, fix.error_m);
        let r = self.tracker.update(&fix, plan.time_s, plan.pred, o);
        let mut fix = fix;
        fix.accuracy = fix.accuracy.tracked(r.sigma_m, r.rejected);
        (fix.lat, fix.lon, fix.error_m) = (r.lat, r.lon, fix.accuracy.sigma_m());
        let truth_error_m = f
            .truth
            .map(|(la, lo)| geo::distance_m(la, lo, r.lat, r.lon));
        TrackFix {
            frame: plan.frame,
            time_s: f.time_s,
            fix,
            measured,
            predicted: plan.pred.map(|p| (p.lat, p.lon)),
            rejected: r.rejected,
            lost: r.lost,
            truth: f.truth,
            truth_error_m,
        }
    }
}

/// The filter's state at its last frame, to be propagated to any later time: what a
/// position stream sends between frames.
#[derive(Debug, Clone, Copy)]
pub struct Estimate {
    x: Axis,
    y: Axis,
    origin: (f64, f64),
    /// The time of the last frame (the track's clock), seconds.
    pub time_s: f64,
    /// Fixes the filter took since it (re)started: the velocity is measured from 2 on.
    pub updates: usize,
}

/// An [`Estimate`] propagated to a later time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Propagated {
    pub lat: f64,
    pub lon: f64,
    /// Velocity north and east, m/s (0 while unknown).
    pub vn_mps: f64,
    pub ve_mps: f64,
    /// 1-sigma per axis of the position (the fits' share: the map's is not in it), metres.
    pub sigma_m: f64,
    /// 1-sigma per axis of the velocity, m/s.
    pub speed_sigma_mps: f64,
    /// The velocity was measured (two fixes or more), not the start's guess.
    pub velocity_known: bool,
}

impl Estimate {
    /// A fix on its own: its position, the velocity unknown (0 with the start's 1-sigma of
    /// 5 m/s), as for frames located without a track.
    pub fn from_fix(fix: &Fix, time_s: f64) -> Estimate {
        let r = fix.accuracy.fit_sigma_m.max(MIN_SIGMA_M).powi(2);
        Estimate {
            x: Axis::new(0.0, r),
            y: Axis::new(0.0, r),
            origin: (fix.lat, fix.lon),
            time_s,
            updates: 1,
        }
    }

    /// The state `dt` seconds after the last frame under the constant-velocity model with
    /// acceleration noise `accel` (m/s^2). With `velocity` (north, east m/s: the autopilot's
    /// own), the position moves with it instead of with the filter's velocity; the
    /// uncertainty grows as the model says either way.
    pub fn at(&self, dt: f64, accel: f64, velocity: Option<(f64, f64)>) -> Propagated {
        let dt = dt.clamp(0.0, MAX_GAP_S);
        let (mut x, mut y) = (self.x, self.y);
        if let Some((vn, ve)) = velocity {
            (x.v, y.v) = (ve, vn);
        }
        x.predict(dt, accel);
        y.predict(dt, accel);
        let (lat, lon) = to_latlon(self.origin, x.p, y.p);
        let known = self.updates >= 2;
        Propagated {
            lat,
            lon,
            vn_mps: if known { self.y.v } else { 0.0 },
            ve_mps: if known { self.x.v } else { 0.0 },
            sigma_m: ((x.pp + y.pp) / 2.0).sqrt(),
            speed_sigma_mps: ((x.vv + y.vv) / 2.0).sqrt(),
            velocity_known: known,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localize::accuracy::{Accuracy, Source};
    use crate::localize::{HeadingSource, RetrievalFix, Search};

    const LAT0: f64 = 46.0;
    const LON0: f64 = -92.0;

    /// A retrieval fix `east` metres east of (LAT0, LON0) with 1-sigma `err`.
    fn fix_at(east: f64, err: f64) -> Fix {
        let lon = LON0 + east / geo::metres_per_deg_lon(LAT0);
        Fix {
            image: String::new(),
            lat: LAT0,
            lon,
            error_m: err,
            accuracy: Accuracy::stated(Source::Retrieval, err, 0.0),
            score: 0.9,
            strategy: Search::Global,
            heading_deg: None,
            heading_source: HeadingSource::Rotations,
            scale: None,
            query_ground_m: None,
            inliers: 1,
            prior: None,
            top: Vec::new(),
            refined: false,
            verified: false,
            retrieval: RetrievalFix {
                lat: LAT0,
                lon,
                error_m: err,
            },
            rerank: None,
            refinement: None,
            stages_ms: Default::default(),
        }
    }

    fn east_of(lon: f64) -> f64 {
        (lon - LON0) * geo::metres_per_deg_lon(LAT0)
    }

    fn frames(n: usize) -> Vec<Frame> {
        (0..n)
            .map(|i| Frame {
                path: format!("f{i}.jpg").into(),
                time_s: Some(i as f64),
                truth: None,
            })
            .collect()
    }

    fn options() -> TrackOptions {
        let mut o = TrackOptions::default();
        o.locate.gps_prior = false;
        o
    }

    /// Runs the tracker over fixes `east[i]` metres east (1-sigma 2 m), recording the prior
    /// and strategy each frame was located with.
    fn run(east: &[f64]) -> (Vec<TrackFix>, Vec<(Option<Prior>, Strategy)>) {
        let mut asked = Vec::new();
        let mut i = 0;
        let out = track_with(&frames(east.len()), &options(), |_, prior, lo| {
            asked.push((prior, lo.strategy));
            i += 1;
            Ok(fix_at(east[i - 1], 2.0))
        });
        (out.into_iter().map(|r| r.unwrap()).collect(), asked)
    }

    /// A steady 5 m/s flight: every fix is accepted, each frame is searched around the
    /// prediction, which is close to the next fix.
    #[test]
    fn a_steady_flight_is_followed() {
        let east: Vec<f64> = (0..6).map(|i| 5.0 * i as f64).collect();
        let (out, asked) = run(&east);
        assert!(out.iter().all(|f| !f.rejected && !f.lost));
        assert_eq!(asked[0], (None, Strategy::Global));
        for (i, (prior, strategy)) in asked.iter().enumerate().skip(1) {
            let p = prior.expect("a prior from the track");
            assert_eq!(
                (p.source, *strategy),
                (PriorSource::Track, Strategy::Neighbor)
            );
            assert!(p.radius_m >= 60.0);
            if i >= 3 {
                // The velocity is learnt: the prediction is within a few metres.
                assert!((east_of(p.lon) - east[i]).abs() < 3.0, "frame {i}");
            }
        }
        assert!((east_of(out[5].fix.lon) - 25.0).abs() < 2.0);
    }

    /// Between frames the state is propagated: position along the learnt velocity, the
    /// uncertainty growing with the time since the last frame; one fix alone has no velocity.
    #[test]
    fn an_estimate_is_propagated_between_frames() {
        let mut track = Track::default();
        let o = options();
        for (i, f) in frames(6).iter().enumerate() {
            let plan = track.plan(i, f, &o);
            track.feed(f, plan, fix_at(5.0 * i as f64, 2.0), &o);
        }
        let e = track.estimate().expect("a running track");
        assert_eq!((e.time_s, e.updates), (5.0, 6));
        let (now, later) = (e.at(0.0, 0.5, None), e.at(1.0, 0.5, None));
        assert!(
            now.velocity_known && (now.ve_mps - 5.0).abs() < 0.5,
            "{now:?}"
        );
        assert!(now.vn_mps.abs() < 0.5 && (east_of(now.lon) - 25.0).abs() < 1.5);
        assert!((east_of(later.lon) - east_of(now.lon) - now.ve_mps).abs() < 1e-6);
        assert!(later.sigma_m > now.sigma_m && later.speed_sigma_mps > now.speed_sigma_mps);
        // The autopilot's velocity moves the position instead of the filter's.
        let ap = e.at(1.0, 0.5, Some((0.0, -5.0)));
        assert!((east_of(ap.lon) - (east_of(now.lon) - 5.0)).abs() < 1e-6);
        assert_eq!(ap.sigma_m, later.sigma_m);
        let alone = Estimate::from_fix(&fix_at(0.0, 2.0), 0.0).at(1.0, 0.5, None);
        assert!(!alone.velocity_known && alone.ve_mps == 0.0);
        assert!(
            alone.sigma_m > 5.0,
            "the unknown velocity widens it: {alone:?}"
        );
        // Lost tracks have no estimate.
        assert!(Track::default().estimate().is_none());
    }

    /// One outlier 400 m off is rejected by the gate: the position is the prediction and the
    /// raw fix is kept in `measured`; the next fix is accepted again.
    #[test]
    fn an_outlier_is_rejected_by_the_gate() {
        let (out, _) = run(&[0.0, 5.0, 10.0, 15.0, 420.0, 25.0]);
        assert!(out[4].rejected && !out[4].lost);
        assert!(
            (east_of(out[4].fix.lon) - 20.0).abs() < 3.0,
            "prediction kept"
        );
        assert!((east_of(out[4].measured.1) - 420.0).abs() < 1e-6);
        assert!(!out[5].rejected && !out[5].lost);
    }

    /// Two rejections in a row lose the track; the next frame is searched globally and
    /// starts a new track wherever it is found, accepted without a gate.
    #[test]
    fn two_misses_lose_the_track_and_a_global_search_reacquires() {
        let (out, asked) = run(&[0.0, 5.0, 10.0, 900.0, 905.0, 910.0, 915.0]);
        assert!(out[3].rejected && !out[3].lost);
        assert!(out[4].rejected && out[4].lost);
        assert_eq!(asked[5], (None, Strategy::Global), "lost: global search");
        assert!(!out[5].rejected && !out[5].lost);
        assert!((east_of(out[5].fix.lon) - 910.0).abs() < 1e-6);
        assert!(out[5].predicted.is_none());
        let p = asked[6].0.expect("tracking again");
        assert!((east_of(p.lon) - 910.0).abs() < 10.0);
        assert!(!out[6].rejected);
    }

    /// A frame long after the last (or at an absurd time, 1e300 s) starts the track over with
    /// a global search instead of predicting over the gap; the frames after it track again.
    /// A time that is not a number counts as the frame's index.
    #[test]
    fn a_frame_after_a_long_gap_starts_the_track_over() {
        for late in [1e4, 1e300, f64::NAN] {
            let mut fr = frames(5);
            fr[3].time_s = Some(late);
            fr[4].time_s = Some(if late.is_finite() { late + 1.0 } else { 4.0 });
            let mut asked = Vec::new();
            let mut i = 0;
            let out = track_with(&fr, &options(), |_, prior, lo| {
                asked.push((prior, lo.strategy));
                i += 1;
                Ok(fix_at(5.0 * (i - 1) as f64, 2.0))
            });
            let out: Vec<TrackFix> = out.into_iter().map(|r| r.unwrap()).collect();
            if late.is_finite() {
                assert_eq!(asked[3], (None, Strategy::Global), "{late}");
                assert!(out[3].predicted.is_none() && !out[3].rejected);
            }
            assert!(out[3].fix.error_m.is_finite());
            let p = asked[4].0.expect("tracking again");
            assert!(
                p.radius_m.is_finite() && p.radius_m < 1000.0,
                "{late}: {p:?}"
            );
            assert!(out.iter().all(|f| !f.rejected), "{late}");
        }
    }

    /// A frame that cannot be located is reported in place and does not break the track.
    #[test]
    fn a_failed_frame_is_reported_in_place() {
        let mut i = 0;
        let out = track_with(&frames(4), &options(), |_, _, _| {
            i += 1;
            if i == 2 {
                Err(Error::image("f1.jpg", "cannot decode"))
            } else {
                Ok(fix_at(5.0 * (i - 1) as f64, 2.0))
            }
        });
        assert!(out[1].is_err());
        assert!(out[3].as_ref().is_ok_and(|f| !f.rejected && f.frame == 3));
    }
}
