//! Fixes to the flight controller as MAVLink 2 messages (the `mavlink` crate's common
//! dialect), over UDP (`udpout:HOST:PORT`), TCP or a serial port (`serial:DEVICE:BAUD`),
//! with a `HEARTBEAT` every second.
//!
//! - ArduPilot (`GPS1_TYPE` or `GPS2_TYPE` = 14, MAVLink): `GPS_INPUT` (232). Position in
//!   degE7, `horiz_accuracy` = the fix's `error_m`, `hdop` derived from it, fix type 3 (3D)
//!   only for a refined fix whose integrity is ok (2 otherwise, which ArduPilot's EKF does
//!   not fuse), `yaw` (cdeg,
//!   36000 = north) only when the heading was measured by the refinement, GPS week and
//!   millisecond of the photo's arrival; altitude, velocities and their accuracies, and
//!   VDOP are flagged as ignored: skyfix does not measure them.
//! - PX4 with auxiliary global position fusion (`EKF2_AGP_CTRL`): `GLOBAL_POSITION_SENSOR`
//!   (296), source `VISION`, `eph` = `error_m`, a retrieval or suspect fix flagged `UNHEALTHY`,
//!   altitudes NaN, `processing_time` from arrival to sending.
//! - PX4 through external vision (`EKF2_EV_CTRL`): `ODOMETRY` (331) in `LOCAL_NED` metres
//!   from the first fix, which is sent once before it as `SET_GPS_GLOBAL_ORIGIN` (48), so
//!   the EKF's local frame is the one the positions are in; the position variance is
//!   `error_m` squared, everything else (height, attitude, velocity) NaN, and `quality` is
//!   100 for a refined fix whose integrity is ok, 1 for any other (`EKF2_EV_QMIN` 2 fuses
//!   trusted fixes only).

use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use mavlink::dialects::common::{
    GlobalPositionFlags, GlobalPositionSrc, GpsFixType, GpsInputIgnoreFlags, MavAutopilot,
    MavEstimatorType, MavFrame, MavMessage, MavModeFlag, MavState, MavType,
    GLOBAL_POSITION_SENSOR_DATA, GPS_INPUT_DATA, HEARTBEAT_DATA, ODOMETRY_DATA,
};
// Superseded in MAVLink by the command MAV_CMD_DO_SET_GLOBAL_ORIGIN (2025), which the PX4
// releases that need ODOMETRY (those without auxiliary global position) do not know.
#[allow(deprecated)]
use mavlink::dialects::common::SET_GPS_GLOBAL_ORIGIN_DATA;
use mavlink::{MavConnection, MavHeader};

use crate::error::{Error, Result};
use crate::localize::{Fix, HeadingSource};

/// Which flight stack the fixes are for (which message carries them).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Autopilot {
    /// `GPS_INPUT`.
    ArduPilot,
    /// `GLOBAL_POSITION_SENSOR`.
    Px4,
    /// `ODOMETRY` from the origin given by `SET_GPS_GLOBAL_ORIGIN`.
    Px4Odometry,
}

crate::named_enum!(Autopilot { ArduPilot => "ardupilot", Px4 => "px4", Px4Odometry => "px4-odometry" });

/// Component id skyfix sends as (`MAV_COMP_ID_ONBOARD_COMPUTER`).
pub const COMPONENT_ID: u8 = 191;
/// Seconds from the UNIX epoch to the GPS epoch (1980-01-06).
const GPS_EPOCH_UNIX_S: u64 = 315_964_800;
/// GPS time runs ahead of UTC by the leap seconds since 1980 (18 since 2017).
const GPS_LEAP_S: u64 = 18;
/// The user range error a DOP is scaled by: `hdop = error_m / 5 m`.
const HDOP_UERE_M: f64 = 5.0;

/// Where and how fixes are sent.
#[derive(Debug, Clone)]
pub struct LinkOptions {
    /// `udpout:HOST:PORT`, `tcpout:HOST:PORT`, `serial:DEVICE:BAUD`...
    pub url: String,
    pub autopilot: Autopilot,
    /// System id: the vehicle's (1 unless changed).
    pub system_id: u8,
    /// The GPS instance fed (`gps_id` of `GPS_INPUT`, `id` of `GLOBAL_POSITION_SENSOR`).
    pub gps_id: u8,
}

/// An open link to the flight controller.
pub struct Link {
    conn: mavlink::Connection<MavMessage>,
    opts: LinkOptions,
    /// The origin of `ODOMETRY` positions: the first fix sent.
    origin: Mutex<Option<(f64, f64)>>,
}

/// GPS week and millisecond of the week at `t`.
pub fn gps_time(t: SystemTime) -> (u16, u32) {
    let unix = t.duration_since(UNIX_EPOCH).unwrap_or_default();
    let gps_ms = (unix.as_millis() as u64)
        .saturating_sub(GPS_EPOCH_UNIX_S * 1000)
        .saturating_add(GPS_LEAP_S * 1000);
    let week_ms = 604_800_000u64;
    ((gps_ms / week_ms) as u16, (gps_ms % week_ms) as u32)
}

fn deg_e7(v: f64) -> i32 {
    (v * 1e7).round() as i32
}

fn micros(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH).unwrap_or_default().as_micros() as u64
}

/// `GPS_INPUT` for `fix`, a photo that arrived at `arrived`.
pub fn gps_input(fix: &Fix, gps_id: u8, arrived: SystemTime) -> GPS_INPUT_DATA {
    let (week, week_ms) = gps_time(arrived);
    // 0 means "no yaw"; north is sent as 36000.
    let yaw = match (fix.heading_source, fix.heading_deg) {
        (HeadingSource::Refined, Some(h)) => match (h.rem_euclid(360.0) * 100.0).round() as u16 {
            0 => 36000,
            cd => cd,
        },
        _ => 0,
    };
    let ignore = GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_ALT
        | GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VDOP
        | GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
        | GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VEL_VERT
        | GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
        | GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY;
    GPS_INPUT_DATA {
        time_usec: micros(arrived),
        time_week_ms: week_ms,
        lat: deg_e7(fix.lat),
        lon: deg_e7(fix.lon),
        alt: 0.0,
        hdop: (fix.error_m / HDOP_UERE_M) as f32,
        vdop: f32::from(u16::MAX),
        vn: 0.0,
        ve: 0.0,
        vd: 0.0,
        speed_accuracy: 0.0,
        horiz_accuracy: fix.error_m as f32,
        vert_accuracy: 0.0,
        ignore_flags: ignore,
        time_week: week,
        gps_id,
        fix_type: if fix.accuracy.trusted() {
            GpsFixType::GPS_FIX_TYPE_3D_FIX
        } else {
            GpsFixType::GPS_FIX_TYPE_2D_FIX
        },
        satellites_visible: 0,
        yaw,
    }
}

/// `GLOBAL_POSITION_SENSOR` for `fix`, a photo that arrived at `arrived`, sent at `now`.
pub fn global_position(
    fix: &Fix,
    id: u8,
    arrived: SystemTime,
    now: SystemTime,
) -> GLOBAL_POSITION_SENSOR_DATA {
    let processing = now.duration_since(arrived).unwrap_or_default();
    GLOBAL_POSITION_SENSOR_DATA {
        time_usec: micros(now),
        processing_time: processing.as_micros().min(u32::MAX as u128) as u32,
        lat: deg_e7(fix.lat),
        lon: deg_e7(fix.lon),
        alt_ellipsoid: f32::NAN,
        alt: f32::NAN,
        eph: fix.error_m as f32,
        epv: f32::NAN,
        target_system: 0,
        target_component: 0,
        id,
        source: GlobalPositionSrc::GLOBAL_POSITION_SRC_VISION,
        flags: if fix.accuracy.trusted() {
            GlobalPositionFlags::empty()
        } else {
            GlobalPositionFlags::GLOBAL_POSITION_UNHEALTHY
        },
    }
}

/// `SET_GPS_GLOBAL_ORIGIN` at `(lat, lon)` for the vehicle `target` (altitude 0: skyfix
/// measures none, the EKF's height comes from its barometer).
#[allow(deprecated)]
pub fn global_origin(
    lat: f64,
    lon: f64,
    target: u8,
    now: SystemTime,
) -> SET_GPS_GLOBAL_ORIGIN_DATA {
    SET_GPS_GLOBAL_ORIGIN_DATA {
        latitude: deg_e7(lat),
        longitude: deg_e7(lon),
        altitude: 0,
        target_system: target,
        time_usec: micros(now),
    }
}

/// `ODOMETRY` for `fix`, a photo that arrived at `arrived`: north and east metres from
/// `origin` (a local tangent plane: `x = dlat * m_per_deg_lat`, `y = dlon * m_per_deg_lon`
/// at the origin's latitude), variance `error_m^2` on both axes, the rest unknown (NaN).
pub fn odometry(fix: &Fix, origin: (f64, f64), arrived: SystemTime) -> ODOMETRY_DATA {
    let (lat0, lon0) = origin;
    let x = (fix.lat - lat0) * crate::geo::metres_per_deg_lat(lat0);
    let y = (fix.lon - lon0) * crate::geo::metres_per_deg_lon(lat0);
    let var = (fix.error_m * fix.error_m) as f32;
    let mut pose = [f32::NAN; 21];
    // Upper triangle row by row: (x, x) is element 0, (y, y) element 6.
    (pose[0], pose[1], pose[6]) = (var, 0.0, var);
    ODOMETRY_DATA {
        time_usec: micros(arrived),
        x: x as f32,
        y: y as f32,
        z: f32::NAN,
        q: [f32::NAN; 4],
        vx: f32::NAN,
        vy: f32::NAN,
        vz: f32::NAN,
        rollspeed: f32::NAN,
        pitchspeed: f32::NAN,
        yawspeed: f32::NAN,
        pose_covariance: pose,
        velocity_covariance: [f32::NAN; 21],
        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
        reset_counter: 0,
        estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VISION,
        quality: if fix.accuracy.trusted() { 100 } else { 1 },
    }
}

/// The `HEARTBEAT` of an onboard computer.
pub fn heartbeat() -> HEARTBEAT_DATA {
    HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    }
}

impl Link {
    /// Opens the link (`--mavlink URL`).
    pub fn open(opts: LinkOptions) -> Result<Arc<Link>> {
        let mut conn = mavlink::connect::<MavMessage>(&opts.url)
            .map_err(|e| Error::invalid("mavlink", &opts.url, e))?;
        conn.set_protocol_version(mavlink::MavlinkVersion::V2);
        Ok(Arc::new(Link {
            conn,
            opts,
            origin: Mutex::new(None),
        }))
    }

    fn send(&self, msg: &MavMessage) -> Result<()> {
        let header = MavHeader {
            system_id: self.opts.system_id,
            component_id: COMPONENT_ID,
            sequence: 0,
        };
        self.conn
            .send(&header, msg)
            .map(|_| ())
            .map_err(|e| Error::Output {
                path: self.opts.url.clone().into(),
                why: format!("cannot send MAVLink: {e}"),
            })
    }

    /// Sends `fix` in the message of the autopilot.
    #[allow(deprecated)]
    pub fn send_fix(&self, fix: &Fix, arrived: SystemTime) -> Result<()> {
        let msg = match self.opts.autopilot {
            Autopilot::ArduPilot => {
                MavMessage::GPS_INPUT(gps_input(fix, self.opts.gps_id, arrived))
            }
            Autopilot::Px4 => MavMessage::GLOBAL_POSITION_SENSOR(global_position(
                fix,
                self.opts.gps_id,
                arrived,
                SystemTime::now(),
            )),
            Autopilot::Px4Odometry => {
                let mut origin = self.origin.lock().unwrap_or_else(|p| p.into_inner());
                let o = match *origin {
                    Some(o) => o,
                    None => {
                        let set =
                            global_origin(fix.lat, fix.lon, self.opts.system_id, SystemTime::now());
                        self.send(&MavMessage::SET_GPS_GLOBAL_ORIGIN(set))?;
                        *origin.insert((fix.lat, fix.lon))
                    }
                };
                MavMessage::ODOMETRY(odometry(fix, o, arrived))
            }
        };
        self.send(&msg)
    }

    /// Sends a `HEARTBEAT` every second from a thread of its own, calling `failed` when a
    /// send fails (the link is retried at the next beat).
    pub fn start_heartbeat(self: &Arc<Self>, failed: impl Fn(Error) + Send + 'static) {
        let link = self.clone();
        std::thread::spawn(move || loop {
            if let Err(e) = link.send(&MavMessage::HEARTBEAT(heartbeat())) {
                failed(e);
            }
            std::thread::sleep(Duration::from_secs(1));
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gps_time_of_a_known_instant() {
        // 2024-01-01T00:00:00Z is GPS week 2295, 86418 s into it (Monday + 18 leap s).
        let t = UNIX_EPOCH + Duration::from_secs(1_704_067_200);
        assert_eq!(gps_time(t), (2295, 86_418_000));
    }

    #[test]
    fn odometry_is_north_east_metres_from_the_origin() {
        use crate::localize::{RetrievalFix, Search};
        let (lat0, lon0) = (46.84, -91.99);
        // 30 m north and 40 m east of the origin, along the geodesic.
        let (lat, lon) = crate::geo::destination(lat0, lon0, 0.0, 30.0);
        let (lat, lon) = crate::geo::destination(lat, lon, 90.0, 40.0);
        let retrieval = RetrievalFix {
            lat,
            lon,
            error_m: 2.0,
        };
        let fix = Fix {
            image: "a.jpg".into(),
            lat,
            lon,
            error_m: 2.0,
            accuracy: crate::localize::accuracy::Accuracy::stated(
                crate::localize::accuracy::Source::Refined,
                2.0,
                0.0,
            ),
            score: 0.8,
            strategy: Search::Global,
            heading_deg: Some(10.0),
            heading_source: HeadingSource::Refined,
            scale: Some(1.0),
            query_ground_m: Some(30.0),
            inliers: 40,
            prior: None,
            top: Vec::new(),
            refined: true,
            verified: false,
            retrieval,
            rerank: None,
            refinement: None,
            stages_ms: Default::default(),
        };
        let o = odometry(&fix, (lat0, lon0), UNIX_EPOCH);
        assert!(
            (o.x - 30.0).abs() < 0.05 && (o.y - 40.0).abs() < 0.05,
            "{o:?}"
        );
        assert_eq!((o.pose_covariance[0], o.pose_covariance[6]), (4.0, 4.0));
        assert_eq!(o.quality, 100);
        let g = gps_input(&fix, 0, UNIX_EPOCH);
        assert_eq!(g.fix_type, GpsFixType::GPS_FIX_TYPE_3D_FIX);

        // The same refined fix, suspect: never a 3D fix, never healthy, never quality 100,
        // and with its own (inflated) accuracy.
        let mut suspect = fix.clone();
        suspect.accuracy = suspect.accuracy.tracked(9.0, true);
        suspect.error_m = suspect.accuracy.sigma_m();
        let g = gps_input(&suspect, 0, UNIX_EPOCH);
        assert_eq!(g.fix_type, GpsFixType::GPS_FIX_TYPE_2D_FIX);
        assert_eq!(g.horiz_accuracy, 9.0);
        let p = global_position(&suspect, 0, UNIX_EPOCH, UNIX_EPOCH);
        assert!(p
            .flags
            .contains(GlobalPositionFlags::GLOBAL_POSITION_UNHEALTHY));
        assert_eq!(odometry(&suspect, (lat0, lon0), UNIX_EPOCH).quality, 1);
    }

    #[test]
    fn messages_round_trip_through_the_parser() {
        let msg = MavMessage::HEARTBEAT(heartbeat());
        let mut buf = Vec::new();
        let h = MavHeader {
            system_id: 1,
            component_id: COMPONENT_ID,
            sequence: 7,
        };
        mavlink::write_v2_msg(&mut buf, h, &msg).unwrap();
        let (hh, back) = mavlink::MavlinkReader::new(&buf[..])
            .read_message::<MavMessage>(mavlink::MavlinkVersion::V2)
            .unwrap();
        assert_eq!((hh.component_id, hh.sequence), (COMPONENT_ID, 7));
        assert_eq!(back, msg);
    }
}
