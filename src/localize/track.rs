//! Tracking a flight: fixes in capture order, each searched around where the motion so far
//! predicts the UAV to be, with loss detection and global recovery.

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::{photo, Fix, LocateOptions, Locator, Prior, Strategy};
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
    /// The photo's own fix (retrieval and fusion). Its `lat`/`lon`/`error_m` are replaced by
    /// the track's filtered estimate; the raw fix is in `measured`.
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
        // Unknown velocity at start: 5 m/s 1-sigma.
        Axis {
            p,
            v: 0.0,
            pp: var,
            pv: 0.0,
            vv: 25.0,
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
    let text = std::fs::read_to_string(spec)
        .map_err(|e| Error::image(spec, format!("cannot read flight: {e}")))?;
    let base = spec.parent().unwrap_or(Path::new("."));
    let mut frames = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(|c| c.trim()).collect();
        if i == 0 && cols[0].eq_ignore_ascii_case("path") {
            continue;
        }
        let p = base.join(cols[0]);
        let truth = match cols.len() {
            1 => None,
            3 => match (cols[1].parse::<f64>(), cols[2].parse::<f64>()) {
                (Ok(la), Ok(lo)) => Some((la, lo)),
                _ => {
                    return Err(Error::invalid(
                        "flight line",
                        format!("{}:{}", spec.display(), i + 1),
                        "expected path,lat,lon",
                    ))
                }
            },
            _ => {
                return Err(Error::invalid(
                    "flight line",
                    format!("{}:{}", spec.display(), i + 1),
                    "expected path or path,lat,lon",
                ))
            }
        };
        let time_s = photo::read_meta_file(&p).ok().and_then(|m| m.time_s);
        frames.push(Frame {
            path: p,
            time_s,
            truth,
        });
    }
    if frames.is_empty() {
        return Err(Error::image(spec, "lists no photos"));
    }
    Ok(frames)
}

/// Tracks `frames`; per-frame errors are returned in place so one bad photo does not end
/// the flight.
///
/// Each fix is gated against the filter's prediction (normalised innovation squared per
/// axis summed, rejected above 13.8, the chi-square 99.9% point for 2 degrees of freedom);
/// accepted fixes update the filter, rejected ones leave the prediction as the position.
/// After `max_misses` rejections in a row the track is lost and the next frame starts over
/// with a global search.
pub fn track(loc: &mut Locator, frames: &[Frame], o: &TrackOptions) -> Vec<Result<TrackFix>> {
    let mut out = Vec::with_capacity(frames.len());
    // Filter state in metres around `origin`, with the time of its last update.
    let mut state: Option<(Axis, Axis, f64)> = None;
    let mut origin: Option<(f64, f64)> = None;
    let mut misses = 0usize;
    for (i, f) in frames.iter().enumerate() {
        let t = f.time_s.unwrap_or(i as f64);
        let to_latlon = |(la0, lo0): (f64, f64), x: f64, y: f64| {
            (
                la0 + y / geo::metres_per_deg_lat(la0),
                lo0 + x / geo::metres_per_deg_lon(la0),
            )
        };
        // Predict.
        let mut pred = state.map(|(mut ax, mut ay, t0)| {
            let dt = (t - t0).max(0.0);
            ax.predict(dt, o.accel_mps2);
            ay.predict(dt, o.accel_mps2);
            (ax, ay)
        });
        let predicted = match (pred, origin) {
            (Some((ax, ay)), Some(org)) => Some(to_latlon(org, ax.p, ay.p)),
            _ => None,
        };
        let mut lo = o.locate.clone();
        let prior = match (pred, predicted) {
            (Some((ax, ay)), Some((lat, lon))) => {
                lo.strategy = Strategy::Neighbor;
                let sd = (ax.pp + ay.pp).sqrt();
                Some(Prior {
                    lat,
                    lon,
                    radius_m: o.window_m.max(3.0 * sd),
                    source: "track",
                })
            }
            _ => {
                lo.strategy = if lo.gps_prior {
                    Strategy::Auto
                } else {
                    Strategy::Global
                };
                None
            }
        };
        let fix = match loc.locate(&f.path, prior, &lo) {
            Ok(fix) => fix,
            Err(e) => {
                out.push(Err(e));
                continue;
            }
        };
        let org = *origin.get_or_insert((fix.lat, fix.lon));
        let (my, mx) = (
            geo::metres_per_deg_lat(org.0),
            geo::metres_per_deg_lon(org.0),
        );
        let (zx, zy) = ((fix.lon - org.1) * mx, (fix.lat - org.0) * my);
        let r = fix.error_m.max(0.5).powi(2);
        let measured = (fix.lat, fix.lon, fix.error_m);
        let mut rejected = false;
        let mut lost = false;
        match pred.as_mut() {
            None => {
                state = Some((Axis::new(zx, r), Axis::new(zy, r), t));
                misses = 0;
            }
            Some((ax, ay)) => {
                let nis = ax.nis(zx, r) + ay.nis(zy, r);
                if nis <= 13.8 && fix.score >= o.locate.min_score {
                    ax.update(zx, r);
                    ay.update(zy, r);
                    misses = 0;
                } else {
                    rejected = true;
                    misses += 1;
                }
                state = Some((*ax, *ay, t));
                if misses >= o.max_misses {
                    lost = true;
                }
            }
        }
        let (ax, ay, _) = state.expect("set above");
        let (lat, lon) = to_latlon(org, ax.p, ay.p);
        let mut fix = fix;
        fix.lat = lat;
        fix.lon = lon;
        fix.error_m = ((ax.pp + ay.pp) / 2.0).sqrt();
        if lost {
            state = None;
            origin = None;
            misses = 0;
        }
        let truth_error_m = f.truth.map(|(la, lo)| geo::distance_m(la, lo, lat, lon));
        out.push(Ok(TrackFix {
            frame: i,
            time_s: f.time_s,
            fix,
            measured,
            predicted,
            rejected,
            lost,
            truth: f.truth,
            truth_error_m,
        }));
    }
    out
}
