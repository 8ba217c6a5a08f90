//! The frame locator of the server: a frame in, its fix and its place in the track out,
//! with the priors it took from the autopilot and what the position stream publishes.

use super::*;
use crate::localize::look::Look;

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
    telemetry: Option<(Arc<telemetry::Telemetry>, f64, super::CameraMount)>,
    /// The latest fix the track accepted: when it arrived, and whether it was trusted.
    accepted: Option<(SystemTime, bool)>,
    /// The track was lost and has not taken a fix since.
    lost: bool,
    published: u64,
    /// Through a catalog: each frame's search assembled from its shards.
    pub(super) catalog: Option<crate::catalog::assemble::CatalogFrames>,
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
            catalog: None,
        }
    }

    /// Frames without a heading or height of their own take the autopilot's from
    /// `telemetry`, the heading turned by `camera_yaw_offset_deg`; with a camera fixed to
    /// the airframe (`mount`), also their look from its pitch and roll.
    pub fn with_telemetry(
        mut self,
        telemetry: Arc<telemetry::Telemetry>,
        camera_yaw_offset_deg: f64,
        mount: super::CameraMount,
    ) -> Engine {
        self.telemetry = Some((telemetry, camera_yaw_offset_deg, mount));
        self
    }

    /// Sets the heading and altitude of `o` (and the look, for a fixed camera) from the
    /// autopilot where neither the caller nor the photo gives them; returns what was taken.
    fn autopilot_priors(&self, f: &FrameIn, o: &mut LocateOptions) -> Option<telemetry::Priors> {
        let (t, offset, mount) = self.telemetry.as_ref()?;
        let meta = crate::localize::photo::read_meta_file(&f.path).unwrap_or_default();
        take_priors(&t.priors(f.arrived), &meta, *offset, *mount, &mut o.query)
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
        let fix = match &mut self.catalog {
            Some(c) => c.locate(&mut self.loc, &f.path, prior, &options),
            None => self.loc.locate(&f.path, prior, &options),
        };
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

/// [`Engine::autopilot_priors`] from the samples `p` nearest a frame whose photo says `meta`.
fn take_priors(
    p: &telemetry::Priors,
    meta: &crate::localize::photo::PhotoMeta,
    offset: f64,
    mount: super::CameraMount,
    q: &mut crate::localize::query::QueryOptions,
) -> Option<telemetry::Priors> {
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
    let own_look = q.look.is_some() || meta.pitch_deg.is_some();
    if let (super::CameraMount::Fixed, false, Some(pt), Some(r)) =
        (mount, own_look, p.pitch_deg, p.roll_deg)
    {
        if let Some(l) = fixed_camera_look(pt, r, offset) {
            q.look = Some(l);
            (used.pitch_deg, used.roll_deg) = (p.pitch_deg, p.roll_deg);
        }
    }
    (used != telemetry::Priors::default()).then_some(used)
}

/// Where a camera fixed to the airframe looks, its top edge `offset_deg` clockwise from the
/// nose, when the vehicle pitches `pitch_deg` (nose up) and rolls `roll_deg` (right wing
/// down): the lean (forward = pitch, right = -roll) turned into the camera's axes (to first
/// order in the angles); None beyond what a look can be.
pub fn fixed_camera_look(pitch_deg: f64, roll_deg: f64, offset_deg: f64) -> Option<Look> {
    let (s, c) = offset_deg.to_radians().sin_cos();
    let (f, r) = (pitch_deg, -roll_deg);
    Look::new("look", f * c + r * s, -f * s + r * c).ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localize::photo::PhotoMeta;
    use crate::localize::query::QueryOptions;

    /// Nose up 5 degrees, right wing down 3: a camera facing forward looks 5 forward and 3
    /// to the left; turned 90 degrees clockwise (its top edge to the right wing), 3 toward
    /// its bottom edge (the left wing) and 5 toward its left edge (the nose).
    #[test]
    fn a_fixed_camera_looks_where_the_airframe_leans_it() {
        let l = fixed_camera_look(5.0, 3.0, 0.0).unwrap();
        assert_eq!((l.forward_deg, l.right_deg), (5.0, -3.0));
        let l = fixed_camera_look(5.0, 3.0, 90.0).unwrap();
        assert!(
            (l.forward_deg + 3.0).abs() < 1e-9 && (l.right_deg + 5.0).abs() < 1e-9,
            "{l:?}"
        );
        assert!(fixed_camera_look(170.0, 0.0, 0.0).is_none());
    }

    /// The look is taken for a fixed camera only, and never over the photo's own.
    #[test]
    fn the_autopilots_attitude_gives_a_fixed_cameras_look() {
        let p = telemetry::Priors {
            pitch_deg: Some(4.0),
            roll_deg: Some(-2.0),
            ..Default::default()
        };
        let none = PhotoMeta::default();
        let mut q = QueryOptions::default();
        let used = take_priors(&p, &none, 0.0, super::super::CameraMount::Fixed, &mut q).unwrap();
        assert_eq!((used.pitch_deg, used.roll_deg), (Some(4.0), Some(-2.0)));
        let l = q.look.unwrap();
        assert_eq!((l.forward_deg, l.right_deg), (4.0, 2.0));
        let mut q = QueryOptions::default();
        assert!(take_priors(&p, &none, 0.0, super::super::CameraMount::Gimbal, &mut q).is_none());
        assert!(q.look.is_none());
        let gimbal = PhotoMeta {
            pitch_deg: Some(-90.0),
            ..Default::default()
        };
        let mut q = QueryOptions::default();
        assert!(take_priors(&p, &gimbal, 0.0, super::super::CameraMount::Fixed, &mut q).is_none());
        assert!(q.look.is_none());
    }
}
