//! The frame locator of the server: a frame in, its fix and its place in the track out,
//! with the priors it took from the autopilot and what the position stream publishes.

use super::*;

/// One frame to locate.
#[derive(Debug, Clone)]
pub struct FrameIn {
    /// Where the photo is.
    pub path: PathBuf,
    /// What the fix calls it (its `image`).
    pub name: String,
    pub options: LocateOptions,
    /// Capture time, seconds (default: the photo's EXIF time, else the arrival clock).
    pub time_s: Option<f64>,
    pub arrived: Instant,
    /// When the photo arrived (or was written, for a watched folder), on the system clock.
    pub arrived_at: SystemTime,
}

/// Where a frame's position stands in the track.
#[derive(Debug, Clone, Serialize)]
pub struct TrackState {
    /// Frame number since the server started.
    pub frame: usize,
    /// The filtered position and its 1-sigma per axis.
    pub lat: f64,
    pub lon: f64,
    pub error_m: f64,
    /// The position predicted for the frame, `[lat, lon]` (kept as it was first spelled).
    pub predicted: Option<(f64, f64)>,
    /// The same as an object, as every other position is.
    pub predicted_at: Option<crate::geo::LatLon>,
    /// The frame's own fix failed the motion gate (it is not sent to the autopilot).
    pub rejected: bool,
    pub lost: bool,
}

/// A change of the track's state worth telling the pilot (a `STATUSTEXT`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrackEvent {
    Lost,
    Recovered,
}

/// A located frame.
#[derive(Debug, Clone)]
pub struct Located {
    /// The frame's own fix, as `locate` reports it.
    pub fix: Fix,
    pub track: Option<TrackState>,
    pub warnings: Vec<String>,
    /// The priors the frame took from the autopilot's telemetry.
    pub autopilot: Option<telemetry::Priors>,
    pub event: Option<TrackEvent>,
}

impl Located {
    /// The fix's JSON object (that of `locate --format json`), with `track` when tracking
    /// and `autopilot` when the frame took priors from the autopilot.
    pub fn json(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(&self.fix).expect("a fix serialises");
        if let Some(t) = &self.track {
            v["track"] = serde_json::to_value(t).expect("a track state serialises");
        }
        if let Some(p) = &self.autopilot {
            v["autopilot"] = serde_json::to_value(p).expect("priors serialise");
        }
        crate::json::tidy(&mut v);
        v
    }

    pub(super) fn rejected(&self) -> bool {
        self.track.as_ref().is_some_and(|t| t.rejected)
    }
}

/// The gallery and its track: what locates frames, one at a time.
pub struct Engine {
    loc: Locator,
    opts: TrackOptions,
    tracking: bool,
    track: Track,
    frames: usize,
    /// The last frame's time and when it arrived.
    clock: Option<(f64, Instant)>,
    /// The autopilot's telemetry (with a MAVLink link) and the camera's yaw offset.
    telemetry: Option<(Arc<telemetry::Telemetry>, f64)>,
    /// The latest fix the track accepted: when it arrived, and whether it was trusted.
    accepted: Option<(SystemTime, bool)>,
    /// The track was lost and has not taken a fix since.
    lost: bool,
    published: u64,
}

impl Engine {
    pub fn new(loc: Locator, opts: TrackOptions, tracking: bool) -> Engine {
        Engine {
            loc,
            opts,
            tracking,
            track: Track::default(),
            frames: 0,
            clock: None,
            telemetry: None,
            accepted: None,
            lost: false,
            published: 0,
        }
    }

    /// Frames without a heading or height of their own take the autopilot's from
    /// `telemetry`, the heading turned by `camera_yaw_offset_deg`.
    pub fn with_telemetry(
        mut self,
        telemetry: Arc<telemetry::Telemetry>,
        camera_yaw_offset_deg: f64,
    ) -> Engine {
        self.telemetry = Some((telemetry, camera_yaw_offset_deg));
        self
    }

    /// Sets the heading and altitude of `o` from the autopilot where neither the caller nor
    /// the photo gives them; returns what was taken.
    fn autopilot_priors(&self, f: &FrameIn, o: &mut LocateOptions) -> Option<telemetry::Priors> {
        let (t, offset) = self.telemetry.as_ref()?;
        let meta = crate::localize::photo::read_meta_file(&f.path).unwrap_or_default();
        let p = t.priors(f.arrived);
        let q = &mut o.query;
        let mut used = telemetry::Priors::default();
        if q.heading_deg.is_none() && q.use_heading && meta.yaw_deg.is_none() {
            if let Some(h) = p.heading_deg {
                q.heading_deg = Some(crate::geo::wrap_deg(h + offset));
                used.heading_deg = Some(h);
            }
        }
        let own_height = q.use_footprint && meta.relative_altitude_m.is_some();
        if q.altitude_m.is_none() && q.footprint_m.is_none() && !own_height {
            if let Some(h) = p.height_m {
                q.altitude_m = Some(h);
                (used.height_m, used.height_from) = (p.height_m, p.height_from);
            }
        }
        (used != telemetry::Priors::default()).then_some(used)
    }

    /// What the position stream sends after `l`, a frame that arrived at `arrived`.
    pub(super) fn publish(&mut self, l: &Located, arrived: SystemTime) -> stream::Published {
        let fix = &l.fix;
        let trusted = fix.accuracy.trusted();
        let estimate = if self.tracking {
            if l.track.as_ref().is_some_and(|t| !t.rejected) {
                self.accepted = Some((arrived, trusted));
            }
            self.track.estimate()
        } else {
            self.accepted = Some((arrived, trusted));
            Some(crate::localize::track::Estimate::from_fix(fix, 0.0))
        };
        if estimate.is_none() {
            self.accepted = None;
        }
        self.published += 1;
        stream::Published {
            estimate,
            at: arrived,
            map_sigma_m: fix.accuracy.map_sigma_m,
            accepted: self.accepted,
            yaw_deg: fix
                .heading_deg
                .filter(|_| fix.heading_source == crate::localize::HeadingSource::Refined),
            seq: self.published,
        }
    }

    pub fn locator(&self) -> &Locator {
        &self.loc
    }

    /// The frame's time for the filter: given, else its EXIF capture time, else the last
    /// frame's time plus the time between their arrivals.
    fn frame_time(&mut self, f: &FrameIn) -> f64 {
        let exif = || {
            crate::localize::photo::read_meta_file(&f.path)
                .ok()
                .and_then(|m| m.time_s)
        };
        let t = f.time_s.or_else(exif).unwrap_or_else(|| match self.clock {
            Some((t0, at)) => t0 + f.arrived.saturating_duration_since(at).as_secs_f64(),
            None => 0.0,
        });
        self.clock = Some((t, f.arrived));
        t
    }

    /// Locates one frame (and feeds it to the track).
    pub fn locate(&mut self, f: &FrameIn) -> Result<Located> {
        let frame = Frame {
            path: f.path.clone(),
            time_s: Some(self.frame_time(f)),
            truth: None,
        };
        let mut asked = f.options.clone();
        let autopilot = self.autopilot_priors(f, &mut asked);
        let mut o = self.opts.clone();
        o.locate = asked.clone();
        let plan = self
            .tracking
            .then(|| self.track.plan(self.frames, &frame, &o));
        self.frames += 1;
        let (prior, options) = match &plan {
            Some(p) if p.prior.is_some() => (p.prior, p.options.clone()),
            // No track yet: the frame is located as `locate` locates it.
            _ => (None, asked),
        };
        let fix = self.loc.locate(&f.path, prior, &options);
        let at = f.path.display().to_string();
        let warnings = self
            .loc
            .warnings
            .drain(..)
            .map(|w| w.replacen(&at, &f.name, 1))
            .collect();
        let mut fix = fix?;
        fix.image = f.name.clone();
        if autopilot.is_some_and(|a| a.heading_deg.is_some())
            && fix.heading_source == crate::localize::HeadingSource::Given
        {
            fix.heading_source = crate::localize::HeadingSource::Autopilot;
        }
        let track = plan.map(|p| {
            let tf = self.track.feed(&frame, p, fix.clone(), &o);
            TrackState {
                frame: tf.frame,
                lat: tf.fix.lat,
                lon: tf.fix.lon,
                error_m: tf.fix.error_m,
                predicted: tf.predicted,
                predicted_at: tf
                    .predicted
                    .map(|(lat, lon)| crate::geo::LatLon { lat, lon }),
                rejected: tf.rejected,
                lost: tf.lost,
            }
        });
        let event = match &track {
            Some(t) if t.lost => {
                self.lost = true;
                Some(TrackEvent::Lost)
            }
            Some(t) if self.lost && !t.rejected => {
                self.lost = false;
                Some(TrackEvent::Recovered)
            }
            _ => None,
        };
        Ok(Located {
            track,
            warnings,
            fix,
            autopilot,
            event,
        })
    }
}
