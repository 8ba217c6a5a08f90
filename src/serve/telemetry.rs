//! The flight controller's own messages, read on the MAVLink link: the vehicle's heading
//! (`ATTITUDE.yaw`, else `GLOBAL_POSITION_INT.hdg`), its pitch and roll (`ATTITUDE`: where
//! a camera fixed to the airframe looks), its height above the ground (a
//! downward `DISTANCE_SENSOR`, else `GLOBAL_POSITION_INT.relative_alt`), its velocity
//! (`GLOBAL_POSITION_INT.vx/vy`) and, when it has one, its real GNSS (`GPS_RAW_INT`).
//!
//! A frame without a heading or an altitude of its own (a live camera writes no EXIF) takes
//! them from the samples nearest its arrival, at most [`MAX_SKEW`] away.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{GpsFixType, MavMessage, MavSensorOrientation};
use serde::Serialize;

/// Farthest a sample may be from the frame it is used for.
pub const MAX_SKEW: Duration = Duration::from_millis(500);
/// Samples kept of each kind (10 s at 10 Hz).
const KEPT: usize = 100;
/// The user range error an HDOP is scaled by when `GPS_RAW_INT` gives no `h_acc`.
const HDOP_UERE_M: f64 = 5.0;

/// Where a frame's height above the ground came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HeightSource {
    /// A downward `DISTANCE_SENSOR`.
    Rangefinder,
    /// `GLOBAL_POSITION_INT.relative_alt` (height above home).
    RelativeAlt,
}

/// The priors a frame took from the autopilot.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Priors {
    /// The vehicle's heading, degrees clockwise from north (before the camera's offset).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heading_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub height_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub height_from: Option<HeightSource>,
    /// The vehicle's pitch (nose up) and roll (right wing down), degrees (`ATTITUDE`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pitch_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub roll_deg: Option<f64>,
}

/// The autopilot's GNSS position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gnss {
    pub lat: f64,
    pub lon: f64,
    /// 1-sigma horizontal, metres (`h_acc`, else HDOP x 5 m).
    pub sigma_m: f64,
}

#[derive(Debug, Default)]
struct Samples {
    attitude_yaw: VecDeque<(Instant, f64)>,
    /// Pitch and roll, degrees.
    attitude_tilt: VecDeque<(Instant, (f64, f64))>,
    hdg: VecDeque<(Instant, f64)>,
    range: VecDeque<(Instant, f64)>,
    relative_alt: VecDeque<(Instant, f64)>,
    velocity: VecDeque<(Instant, (f64, f64))>,
    gnss: Option<(Instant, Gnss)>,
    messages: u64,
}

/// What the autopilot told us, shared between the link's reader and the worker.
#[derive(Debug, Default)]
pub struct Telemetry {
    samples: Mutex<Samples>,
}

fn push<T>(q: &mut VecDeque<(Instant, T)>, at: Instant, v: T) {
    if q.len() == KEPT {
        q.pop_front();
    }
    q.push_back((at, v));
}

/// The sample of `q` nearest `t`, if within [`MAX_SKEW`].
fn nearest<T: Copy>(q: &VecDeque<(Instant, T)>, t: Instant) -> Option<T> {
    let skew = |at: Instant| at.max(t) - at.min(t);
    q.iter()
        .min_by_key(|(at, _)| skew(*at))
        .filter(|(at, _)| skew(*at) <= MAX_SKEW)
        .map(|(_, v)| *v)
}

/// A value the autopilot marks unknown (`UINT16_MAX` heading) or cannot be true is left out.
fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

impl Telemetry {
    /// Takes what is useful from `msg`, received at `at`.
    pub fn observe(&self, msg: &MavMessage, at: Instant) {
        let mut s = self.samples.lock().unwrap_or_else(|p| p.into_inner());
        s.messages += 1;
        match msg {
            MavMessage::ATTITUDE(a) => {
                if let Some(y) = finite(f64::from(a.yaw)) {
                    push(
                        &mut s.attitude_yaw,
                        at,
                        crate::geo::wrap_deg(y.to_degrees()),
                    );
                }
                if let (Some(p), Some(r)) = (finite(f64::from(a.pitch)), finite(f64::from(a.roll)))
                {
                    push(&mut s.attitude_tilt, at, (p.to_degrees(), r.to_degrees()));
                }
            }
            MavMessage::GLOBAL_POSITION_INT(g) => {
                if g.hdg != u16::MAX {
                    push(&mut s.hdg, at, f64::from(g.hdg) / 100.0);
                }
                push(&mut s.relative_alt, at, f64::from(g.relative_alt) / 1000.0);
                let v = (f64::from(g.vx) / 100.0, f64::from(g.vy) / 100.0);
                push(&mut s.velocity, at, v);
            }
            MavMessage::DISTANCE_SENSOR(d)
                if d.orientation == MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270
                    && d.current_distance >= d.min_distance
                    && d.current_distance <= d.max_distance
                    && d.current_distance > 0 =>
            {
                push(&mut s.range, at, f64::from(d.current_distance) / 100.0);
            }
            MavMessage::GPS_RAW_INT(g)
                if matches!(
                    g.fix_type,
                    GpsFixType::GPS_FIX_TYPE_3D_FIX
                        | GpsFixType::GPS_FIX_TYPE_DGPS
                        | GpsFixType::GPS_FIX_TYPE_RTK_FLOAT
                        | GpsFixType::GPS_FIX_TYPE_RTK_FIXED
                ) =>
            {
                let sigma_m = if g.h_acc > 0 {
                    f64::from(g.h_acc) / 1000.0
                } else if g.eph != u16::MAX {
                    f64::from(g.eph) / 100.0 * HDOP_UERE_M
                } else {
                    return;
                };
                let gnss = Gnss {
                    lat: f64::from(g.lat) / 1e7,
                    lon: f64::from(g.lon) / 1e7,
                    sigma_m,
                };
                s.gnss = Some((at, gnss));
            }
            _ => {}
        }
    }

    /// The priors for a frame that arrived at `t`.
    pub fn priors(&self, t: Instant) -> Priors {
        let s = self.samples.lock().unwrap_or_else(|p| p.into_inner());
        let heading_deg = nearest(&s.attitude_yaw, t).or_else(|| nearest(&s.hdg, t));
        let (height_m, height_from) = match nearest(&s.range, t) {
            Some(h) => (Some(h), Some(HeightSource::Rangefinder)),
            None => match nearest(&s.relative_alt, t).filter(|h| *h > 0.0) {
                Some(h) => (Some(h), Some(HeightSource::RelativeAlt)),
                None => (None, None),
            },
        };
        let tilt = nearest(&s.attitude_tilt, t);
        Priors {
            heading_deg,
            height_m,
            height_from,
            pitch_deg: tilt.map(|t| t.0),
            roll_deg: tilt.map(|t| t.1),
        }
    }

    /// The autopilot's velocity (north, east m/s) at `t`, when a sample is near it.
    pub fn velocity(&self, t: Instant) -> Option<(f64, f64)> {
        let s = self.samples.lock().unwrap_or_else(|p| p.into_inner());
        nearest(&s.velocity, t)
    }

    /// The autopilot's GNSS fix, when one came within the last second of `t`.
    pub fn gnss(&self, t: Instant) -> Option<Gnss> {
        let s = self.samples.lock().unwrap_or_else(|p| p.into_inner());
        s.gnss
            .filter(|(at, _)| t.saturating_duration_since(*at) <= Duration::from_secs(1))
            .map(|(_, g)| g)
    }

    /// Messages received from the vehicle.
    pub fn messages(&self) -> u64 {
        self.samples
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .messages
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{
        ATTITUDE_DATA, DISTANCE_SENSOR_DATA, GLOBAL_POSITION_INT_DATA,
    };

    fn gpi(hdg: u16, rel_mm: i32) -> MavMessage {
        MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
            relative_alt: rel_mm,
            vx: 300,
            vy: -400,
            hdg,
            ..Default::default()
        })
    }

    #[test]
    fn priors_come_from_the_samples_nearest_the_frame() {
        let t = Telemetry::default();
        let t0 = Instant::now();
        let ms = |n: u64| t0 + Duration::from_millis(n);
        t.observe(&gpi(9000, 50_000), ms(0));
        let p = t.priors(ms(100));
        // No attitude: the heading of GLOBAL_POSITION_INT, the height above home.
        assert_eq!(p.heading_deg, Some(90.0));
        assert_eq!(
            (p.height_m, p.height_from),
            (Some(50.0), Some(HeightSource::RelativeAlt))
        );
        assert_eq!(t.velocity(ms(100)), Some((3.0, -4.0)));
        let att = |yaw: f32| {
            MavMessage::ATTITUDE(ATTITUDE_DATA {
                yaw,
                pitch: 0.1,
                roll: -0.05,
                ..Default::default()
            })
        };
        t.observe(&att(-std::f32::consts::FRAC_PI_2), ms(200));
        t.observe(&att(std::f32::consts::FRAC_PI_2), ms(1000));
        let range = MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
            min_distance: 20,
            max_distance: 4000,
            current_distance: 4210,
            orientation: MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270,
            ..Default::default()
        });
        // Beyond the sensor's range: left out.
        t.observe(&range, ms(250));
        if let MavMessage::DISTANCE_SENSOR(mut d) = range {
            d.current_distance = 4000;
            t.observe(&MavMessage::DISTANCE_SENSOR(d), ms(260));
        }
        let p = t.priors(ms(300));
        assert!((p.heading_deg.unwrap() - 270.0).abs() < 1e-4, "{p:?}");
        assert!(
            (p.pitch_deg.unwrap() - 0.1f64.to_degrees()).abs() < 1e-4,
            "{p:?}"
        );
        assert!(
            (p.roll_deg.unwrap() + 0.05f64.to_degrees()).abs() < 1e-4,
            "{p:?}"
        );
        assert_eq!(
            (p.height_m, p.height_from),
            (Some(40.0), Some(HeightSource::Rangefinder))
        );
        // Nothing within half a second of the frame: no prior.
        let late = t.priors(ms(5000));
        assert_eq!(late, Priors::default());
        // An unknown heading (UINT16_MAX) is no heading.
        let u = Telemetry::default();
        u.observe(&gpi(u16::MAX, 0), ms(0));
        assert_eq!(u.priors(ms(0)), Priors::default());
    }
}
