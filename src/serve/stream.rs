//! The position stream: one message every `1 / rate` seconds, whatever the frame rate.
//!
//! A flight controller holds a GPS healthy only while its messages come at a steady rate
//! (ArduPilot: a mean interval under 215 ms, no gap over 245 ms), while visual fixes come
//! once a second or slower. Between fixes the track's state ([`Estimate`]) is propagated
//! to each message's own time with the constant-velocity model: the position moves with the
//! velocity and the stated accuracy grows with the time since the last frame. A message is
//! a fix (3D) only while the latest fix the track accepted was trusted (refined, integrity
//! ok), is younger than `max_fix_age_s` and the propagated accuracy is within
//! `max_accuracy_m`; otherwise the stream goes on, flagged "no fix".

use std::time::{Duration, SystemTime};

use crate::error::Result;
use crate::localize::track::{Estimate, Propagated};
use crate::value::{number, Bound};

/// How the stream runs.
#[derive(Debug, Clone, Copy)]
pub struct StreamOptions {
    /// Messages per second (1..=50).
    pub rate_hz: f64,
    /// Oldest accepted fix a 3D fix may stand on, seconds.
    pub max_fix_age_s: f64,
    /// Largest propagated 1-sigma (fit and map) sent as a 3D fix, metres.
    pub max_accuracy_m: f64,
    /// `satellites_visible` of a 3D fix in `GPS_INPUT` (0: none claimed).
    pub satellites: u8,
    /// Acceleration noise of the propagation, m/s^2 (the track's).
    pub accel_mps2: f64,
}

impl Default for StreamOptions {
    fn default() -> Self {
        StreamOptions {
            rate_hz: 5.0,
            max_fix_age_s: 3.0,
            max_accuracy_m: 30.0,
            satellites: 0,
            accel_mps2: 0.5,
        }
    }
}

impl StreamOptions {
    pub fn validate(&self) -> Result<()> {
        number("rate-hz", self.rate_hz, Bound::Incl(1.0), Bound::Incl(50.0))?;
        number(
            "max-fix-age-s",
            self.max_fix_age_s,
            Bound::Open,
            Bound::Incl(600.0),
        )?;
        number(
            "max-accuracy-m",
            self.max_accuracy_m,
            Bound::Open,
            Bound::Incl(1e4),
        )?;
        Ok(())
    }

    /// Time between messages.
    pub fn period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.rate_hz)
    }
}

/// What the server knows after its latest frame: what every message until the next frame
/// is computed from.
#[derive(Debug, Clone, Copy)]
pub struct Published {
    /// The track's state (None: not started, or lost at this frame).
    pub estimate: Option<Estimate>,
    /// The system time the estimate is for: the frame's arrival.
    pub at: SystemTime,
    /// 1-sigma of the map's own error, metres (common to every fix of the flight).
    pub map_sigma_m: f64,
    /// The latest fix the track accepted: when it arrived, and whether it was trusted.
    pub accepted: Option<(SystemTime, bool)>,
    /// The heading the latest frame's refinement measured, degrees.
    pub yaw_deg: Option<f64>,
    /// Frames published so far (a new value: the first message after a frame).
    pub seq: u64,
}

/// One message's content.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// The time the position is for (the send time).
    pub time: SystemTime,
    /// The propagated state.
    pub state: Propagated,
    /// 1-sigma per axis of the position, fit and map, metres (`horiz_accuracy`, `eph`).
    pub accuracy_m: f64,
    /// A 3D fix (otherwise "no fix").
    pub fix: bool,
    /// Seconds since the latest accepted fix.
    pub fix_age_s: Option<f64>,
    /// The measured heading, only in the first message after the frame that measured it.
    pub yaw_deg: Option<f64>,
}

/// The message for time `now` from `p` (None when there is no estimate to send). `velocity`
/// (north, east m/s) is the autopilot's own, when it is fresh; `first` says this is the
/// first message since `p` was published.
pub fn sample(
    p: &Published,
    now: SystemTime,
    o: &StreamOptions,
    velocity: Option<(f64, f64)>,
    first: bool,
) -> Option<Sample> {
    let e = p.estimate?;
    let dt = now.duration_since(p.at).unwrap_or_default().as_secs_f64();
    let state = e.at(dt, o.accel_mps2, velocity);
    let accuracy_m = state.sigma_m.hypot(p.map_sigma_m);
    let fix_age_s = p
        .accepted
        .map(|(at, _)| now.duration_since(at).unwrap_or_default().as_secs_f64());
    let trusted = p.accepted.is_some_and(|(_, t)| t);
    let fresh = fix_age_s.is_some_and(|a| a <= o.max_fix_age_s);
    Some(Sample {
        time: now,
        state,
        accuracy_m,
        fix: trusted && fresh && accuracy_m <= o.max_accuracy_m,
        fix_age_s,
        yaw_deg: if first { p.yaw_deg } else { None },
    })
}

/// Calls `tick` every `period` on an absolute schedule (a late tick does not shift the
/// ones after it, so the mean interval is the period) until `stop` says so.
pub fn every(period: Duration, stop: impl Fn() -> bool, mut tick: impl FnMut(SystemTime)) {
    let mut next = std::time::Instant::now();
    while !stop() {
        tick(SystemTime::now());
        next += period;
        let now = std::time::Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            // More than a period behind (a stalled link): start the schedule again.
            next = now;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localize::accuracy::{Accuracy, Source};
    use crate::localize::track::{Frame, Track, TrackOptions};
    use crate::localize::{Fix, HeadingSource, RetrievalFix, Search};
    use std::time::UNIX_EPOCH;

    fn fix(east: f64, trusted: bool) -> Fix {
        let lon = -92.0 + east / crate::geo::metres_per_deg_lon(46.0);
        let source = if trusted {
            Source::Refined
        } else {
            Source::Retrieval
        };
        Fix {
            image: String::new(),
            lat: 46.0,
            lon,
            error_m: 2.0,
            accuracy: Accuracy::stated(source, 2.0, 0.0),
            score: 0.9,
            strategy: Search::Global,
            heading_deg: None,
            heading_source: HeadingSource::Rotations,
            scale: None,
            query_ground_m: None,
            inliers: 1,
            prior: None,
            top: Vec::new(),
            refined: trusted,
            verified: false,
            retrieval: RetrievalFix {
                lat: 46.0,
                lon,
                error_m: 2.0,
            },
            rerank: None,
            refinement: None,
            stages_ms: Default::default(),
        }
    }

    /// A 5 m/s flight east, a fix a second: the estimate after the last one.
    fn flown(trusted: bool) -> Estimate {
        let (mut track, mut o) = (Track::default(), TrackOptions::default());
        o.locate.gps_prior = false;
        for i in 0..5 {
            let f = Frame {
                path: "f.jpg".into(),
                time_s: Some(i as f64),
                truth: None,
            };
            let plan = track.plan(i, &f, &o);
            track.feed(&f, plan, fix(5.0 * i as f64, trusted), &o);
        }
        track.estimate().unwrap()
    }

    fn published(e: Estimate, trusted: bool) -> Published {
        let at = UNIX_EPOCH + Duration::from_secs(1_000_000);
        Published {
            estimate: Some(e),
            at,
            map_sigma_m: 3.0,
            accepted: Some((at, trusted)),
            yaw_deg: Some(80.0),
            seq: 1,
        }
    }

    #[test]
    fn a_fix_only_while_trusted_fresh_and_accurate() {
        let o = StreamOptions::default();
        let p = published(flown(true), true);
        let at = |s: f64| p.at + Duration::from_secs_f64(s);
        let s0 = sample(&p, at(0.0), &o, None, true).unwrap();
        assert!(s0.fix && s0.yaw_deg == Some(80.0) && s0.state.velocity_known);
        assert!(s0.accuracy_m > 3.0 && s0.accuracy_m < 4.0, "{s0:?}");
        let s1 = sample(&p, at(1.0), &o, None, false).unwrap();
        assert!(s1.fix && s1.yaw_deg.is_none() && s1.accuracy_m > s0.accuracy_m);
        assert!((s1.state.lon - s0.state.lon) > 0.0, "moves east");
        // Older than max-fix-age-s: the stream goes on, no longer a fix.
        let old = sample(&p, at(3.5), &o, None, false).unwrap();
        assert!(!old.fix && old.fix_age_s.unwrap() > 3.0);
        // Accurate enough only under max-accuracy-m.
        let tight = StreamOptions {
            max_accuracy_m: 3.0,
            ..o
        };
        assert!(!sample(&p, at(0.0), &tight, None, false).unwrap().fix);
        // An untrusted accepted fix, or no estimate at all.
        assert!(
            !sample(&published(flown(false), false), at(0.0), &o, None, true)
                .unwrap()
                .fix
        );
        let none = Published {
            estimate: None,
            ..p
        };
        assert!(sample(&none, at(0.0), &o, None, true).is_none());
    }

    #[test]
    fn rates_are_checked() {
        for r in [0.5, 51.0, f64::NAN] {
            let o = StreamOptions {
                rate_hz: r,
                ..Default::default()
            };
            assert!(o.validate().is_err(), "{r}");
        }
        assert_eq!(
            StreamOptions::default().period(),
            Duration::from_millis(200)
        );
    }
}
