//! The position stream to the flight controller as MAVLink 2 messages (the `mavlink`
//! crate's common dialect) over UDP (`udpout:`, `udpin:`), TCP (`tcpout:`, `tcpin:`) or a
//! serial port (`serial:DEVICE:BAUD`), with a `HEARTBEAT` every second, `STATUSTEXT` on
//! start, stop, track loss and recovery, and the vehicle's telemetry read back
//! ([`super::telemetry`]). Each message is one [`Sample`] of the stream: the position
//! predicted for its own send time, its 1-sigma (fit and map) and velocity.
//!
//! - ArduPilot (`GPS1_TYPE` or `GPS2_TYPE` = 14, MAVLink): `GPS_INPUT` (232). Position in
//!   degE7, `horiz_accuracy` = the sample's accuracy, `hdop` = accuracy / 5 m, fix type 3
//!   (3D) only while the stream has a fix (see [`super::stream`]), else 1 (`NO_FIX`: in
//!   MAVLink 0 means "no GPS connected"); `vn`/`ve` with `speed_accuracy`; `yaw` (cdeg,
//!   36000 = north) only in the first message after a refined heading; GPS week and
//!   millisecond of the send time; altitude, vertical velocity and VDOP flagged ignored.
//! - PX4 with auxiliary global position fusion (`EKF2_AGP_CTRL`): `GLOBAL_POSITION_SENSOR`
//!   (296), source `VISION`, `eph` = accuracy, `UNHEALTHY` unless a fix, altitudes NaN,
//!   `processing_time` 0 (the position is for `time_usec`). The message has no velocity.
//! - PX4 through external vision (`EKF2_EV_CTRL`): `ODOMETRY` (331) in `LOCAL_NED` metres
//!   from the first position sent, which is sent once before it as `SET_GPS_GLOBAL_ORIGIN`
//!   (48), so the EKF's local frame is the one the positions are in; position variance =
//!   accuracy squared; velocity north/east in the same frame with its variance (`vz` 0 with
//!   a variance of 100 m^2/s^2, since PX4 takes a velocity only when all three axes are
//!   finite); height and attitude NaN; `quality` 100 for a fix, 1 otherwise (`EKF2_EV_QMIN`
//!   2 fuses fixes only).

use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use mavlink::dialects::common::{
    GlobalPositionFlags, GlobalPositionSrc, GpsFixType, GpsInputIgnoreFlags, MavAutopilot,
    MavEstimatorType, MavFrame, MavMessage, MavModeFlag, MavSeverity, MavState, MavType,
    GLOBAL_POSITION_SENSOR_DATA, GPS_INPUT_DATA, HEARTBEAT_DATA, ODOMETRY_DATA, STATUSTEXT_DATA,
};
// Superseded in MAVLink by the command MAV_CMD_DO_SET_GLOBAL_ORIGIN (2025), which the PX4
// releases that need ODOMETRY (those without auxiliary global position) do not know.
#[allow(deprecated)]
use mavlink::dialects::common::SET_GPS_GLOBAL_ORIGIN_DATA;
use mavlink::{MavConnection, MavHeader};

use super::stream::Sample;
use super::telemetry::Telemetry;
use crate::error::{Error, Result};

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
/// Variance of the vertical velocity skyfix does not measure (sent as 0), m^2/s^2.
const VZ_UNKNOWN_VAR: f32 = 100.0;
/// The speed accuracy sent while there is no estimate, m/s (the track's start).
const START_SPEED_SIGMA: f64 = 5.0;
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
    /// The connection (None while a TCP link waits for its peer).
    conn: RwLock<Option<Arc<Conn>>>,
    opts: LinkOptions,
    /// A TCP link: connected in the background, and again after its peer went away.
    tcp: bool,
    /// The origin of `ODOMETRY` positions: the first fix sent.
    origin: Mutex<Option<(f64, f64)>>,
}

type Conn = mavlink::Connection<MavMessage>;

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

/// `GPS_INPUT` for the stream's message `s` (None: no estimate yet, or the track lost),
/// sent at `now`: a 3D fix only when `s.fix`, otherwise `NO_FIX` (ArduPilot keeps the GPS
/// present but neither uses nor fuses the position). The velocity north and east with its
/// accuracy; altitude, vertical velocity and VDOP are flagged as ignored: skyfix does not
/// measure them.
pub fn gps_input(
    s: Option<&Sample>,
    gps_id: u8,
    satellites: u8,
    now: SystemTime,
) -> GPS_INPUT_DATA {
    let (week, week_ms) = gps_time(now);
    // 0 means "no yaw"; north is sent as 36000.
    let yaw = match s.and_then(|s| s.yaw_deg) {
        Some(h) => match (crate::geo::wrap_deg(h) * 100.0).round() as u16 {
            0 | 36000.. => 36000,
            cd => cd,
        },
        None => 0,
    };
    // The velocity is always sent with its accuracy, the start's 0 +- 5 m/s included:
    // ArduPilot keeps the last velocity (zero at first) when it is flagged ignored, and EKF3
    // fuses GPS velocity by default, so "ignored" would be fused as a confident zero.
    let ignore = GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_ALT
        | GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VDOP
        | GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VEL_VERT
        | GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY;
    let fix = s.is_some_and(|s| s.fix);
    let (lat, lon, acc) = s.map_or((0.0, 0.0, 0.0), |s| {
        (s.state.lat, s.state.lon, s.accuracy_m)
    });
    let (vn, ve, sacc) = s.map_or((0.0, 0.0, START_SPEED_SIGMA), |s| {
        (s.state.vn_mps, s.state.ve_mps, s.state.speed_sigma_mps)
    });
    GPS_INPUT_DATA {
        time_usec: micros(now),
        time_week_ms: week_ms,
        lat: deg_e7(lat),
        lon: deg_e7(lon),
        alt: 0.0,
        hdop: if s.is_some() {
            (acc / HDOP_UERE_M) as f32
        } else {
            f32::from(u16::MAX)
        },
        vdop: f32::from(u16::MAX),
        vn: vn as f32,
        ve: ve as f32,
        vd: 0.0,
        speed_accuracy: sacc as f32,
        horiz_accuracy: acc as f32,
        vert_accuracy: 0.0,
        ignore_flags: ignore,
        time_week: week,
        gps_id,
        fix_type: if fix {
            GpsFixType::GPS_FIX_TYPE_3D_FIX
        } else {
            GpsFixType::GPS_FIX_TYPE_NO_FIX
        },
        satellites_visible: if fix { satellites } else { 0 },
        yaw,
    }
}

/// `GLOBAL_POSITION_SENSOR` for the stream's message `s` (the position is for its own
/// time, so `processing_time` is 0); flagged `UNHEALTHY` unless it is a 3D fix.
pub fn global_position(s: &Sample, id: u8) -> GLOBAL_POSITION_SENSOR_DATA {
    GLOBAL_POSITION_SENSOR_DATA {
        time_usec: micros(s.time),
        processing_time: 0,
        lat: deg_e7(s.state.lat),
        lon: deg_e7(s.state.lon),
        alt_ellipsoid: f32::NAN,
        alt: f32::NAN,
        eph: s.accuracy_m as f32,
        epv: f32::NAN,
        target_system: 0,
        target_component: 0,
        id,
        source: GlobalPositionSrc::GLOBAL_POSITION_SRC_VISION,
        flags: if s.fix {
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

/// `ODOMETRY` for the stream's message `s`: north and east metres from `origin` (a local
/// tangent plane: `x = dlat * m_per_deg_lat`, `y = dlon * m_per_deg_lon` at the origin's
/// latitude), variance `accuracy_m^2` on both axes; the velocity north and east in the same
/// local NED frame (`child_frame_id`) with its variance once the track measured it; height
/// and attitude unknown (NaN). `quality` 100 for a 3D fix, 1 otherwise.
pub fn odometry(s: &Sample, origin: (f64, f64)) -> ODOMETRY_DATA {
    let (lat0, lon0) = origin;
    let x = (s.state.lat - lat0) * crate::geo::metres_per_deg_lat(lat0);
    let y = (s.state.lon - lon0) * crate::geo::metres_per_deg_lon(lat0);
    let var = (s.accuracy_m * s.accuracy_m) as f32;
    // Upper triangles row by row: (x, x) is element 0, (y, y) element 6.
    let mut pose = [f32::NAN; 21];
    (pose[0], pose[1], pose[6]) = (var, 0.0, var);
    let mut vel_cov = [f32::NAN; 21];
    let (vx, vy, vz) = if s.state.velocity_known {
        let v = s.state.speed_sigma_mps.powi(2) as f32;
        (vel_cov[0], vel_cov[1], vel_cov[6], vel_cov[11]) = (v, 0.0, v, VZ_UNKNOWN_VAR);
        (s.state.vn_mps as f32, s.state.ve_mps as f32, 0.0)
    } else {
        (f32::NAN, f32::NAN, f32::NAN)
    };
    ODOMETRY_DATA {
        time_usec: micros(s.time),
        x: x as f32,
        y: y as f32,
        z: f32::NAN,
        q: [f32::NAN; 4],
        vx,
        vy,
        vz,
        rollspeed: f32::NAN,
        pitchspeed: f32::NAN,
        yawspeed: f32::NAN,
        pose_covariance: pose,
        velocity_covariance: vel_cov,
        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        reset_counter: 0,
        estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VISION,
        quality: if s.fix { 100 } else { 1 },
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
    /// Opens the link (`--mavlink URL`). UDP and serial links open here (a bad address or
    /// device is an error now); a TCP link (`tcpout:` to a peer that may not be up yet,
    /// `tcpin:` waiting for one) connects from a thread of its own, and reconnects when the
    /// peer goes away.
    pub fn open(opts: LinkOptions) -> Result<Arc<Link>> {
        let addr = mavlink::ConnectionAddress::parse_address(&opts.url)
            .map_err(|e| Error::invalid("mavlink", &opts.url, e))?;
        let tcp = matches!(addr, mavlink::ConnectionAddress::Tcp(_));
        let conn = if tcp {
            None
        } else {
            Some(Arc::new(Self::connect(&opts)?))
        };
        let link = Arc::new(Link {
            conn: RwLock::new(conn),
            opts,
            tcp,
            origin: Mutex::new(None),
        });
        if tcp {
            let l = link.clone();
            std::thread::spawn(move || l.keep_connected());
        }
        Ok(link)
    }

    fn connect(opts: &LinkOptions) -> Result<Conn> {
        let mut conn = mavlink::connect::<MavMessage>(&opts.url)
            .map_err(|e| Error::invalid("mavlink", &opts.url, e))?;
        conn.set_protocol_version(mavlink::MavlinkVersion::V2);
        Ok(conn)
    }

    fn conn(&self) -> Option<Arc<Conn>> {
        self.conn.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// A TCP link whose peer went away: dropped, to be connected again.
    fn lost(&self) {
        if self.tcp {
            *self.conn.write().unwrap_or_else(|p| p.into_inner()) = None;
        }
    }

    /// Connects a TCP link whenever it is not (every second while the peer is not there).
    fn keep_connected(&self) {
        loop {
            if self.conn().is_none() {
                if let Ok(c) = Self::connect(&self.opts) {
                    *self.conn.write().unwrap_or_else(|p| p.into_inner()) = Some(Arc::new(c));
                }
            }
            std::thread::sleep(Duration::from_secs(1));
        }
    }

    fn send(&self, msg: &MavMessage) -> Result<()> {
        let header = MavHeader {
            system_id: self.opts.system_id,
            component_id: COMPONENT_ID,
            sequence: 0,
        };
        let fail = |why: String| Error::Output {
            path: self.opts.url.clone().into(),
            why,
        };
        let conn = self
            .conn()
            .ok_or_else(|| fail("cannot send MAVLink: not connected yet".into()))?;
        conn.send(&header, msg).map(|_| ()).map_err(|e| {
            self.lost();
            fail(format!("cannot send MAVLink: {e}"))
        })
    }

    /// Reads the vehicle's messages (those of `system_id`, from any component but ours)
    /// into `telemetry`, from a thread of its own.
    pub fn start_reader(self: &Arc<Self>, telemetry: Arc<Telemetry>) {
        let link = self.clone();
        std::thread::spawn(move || loop {
            let Some(conn) = link.conn() else {
                std::thread::sleep(Duration::from_millis(100));
                continue;
            };
            match conn.recv() {
                Ok((h, msg)) => {
                    if h.system_id == link.opts.system_id && h.component_id != COMPONENT_ID {
                        telemetry.observe(&msg, std::time::Instant::now());
                    }
                }
                Err(mavlink::error::MessageReadError::Io(e))
                    if !matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    link.lost();
                    std::thread::sleep(Duration::from_millis(100));
                }
                Err(_) => {}
            }
        });
    }

    /// Sends the stream's message `s` in the message of the autopilot (`GPS_INPUT` says
    /// "no fix" when there is none; the PX4 messages are not sent without an estimate).
    #[allow(deprecated)]
    pub fn send_sample(&self, s: Option<&Sample>, satellites: u8, now: SystemTime) -> Result<()> {
        let msg = match (self.opts.autopilot, s) {
            (Autopilot::ArduPilot, s) => {
                MavMessage::GPS_INPUT(gps_input(s, self.opts.gps_id, satellites, now))
            }
            (Autopilot::Px4, Some(s)) => {
                MavMessage::GLOBAL_POSITION_SENSOR(global_position(s, self.opts.gps_id))
            }
            (Autopilot::Px4Odometry, Some(s)) => {
                let mut origin = self.origin.lock().unwrap_or_else(|p| p.into_inner());
                let o = match *origin {
                    Some(o) => o,
                    None => {
                        let (lat, lon) = (s.state.lat, s.state.lon);
                        let set = global_origin(lat, lon, self.opts.system_id, now);
                        self.send(&MavMessage::SET_GPS_GLOBAL_ORIGIN(set))?;
                        *origin.insert((lat, lon))
                    }
                };
                MavMessage::ODOMETRY(odometry(s, o))
            }
            (_, None) => return Ok(()),
        };
        self.send(&msg)
    }

    /// Sends a `STATUSTEXT` (shown by ground stations, logged by the autopilot), cut to the
    /// message's 50 bytes.
    pub fn status_text(&self, severity: MavSeverity, text: &str) -> Result<()> {
        let mut buf = [0u8; 50];
        let mut n = 0;
        for c in text.chars() {
            let l = c.len_utf8();
            if n + l > buf.len() {
                break;
            }
            c.encode_utf8(&mut buf[n..]);
            n += l;
        }
        self.send(&MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity,
            text: buf.into(),
            id: 0,
            chunk_seq: 0,
        }))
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

    fn sample(lat: f64, lon: f64, fix: bool, velocity_known: bool) -> Sample {
        Sample {
            time: UNIX_EPOCH + Duration::from_secs(1_704_067_200),
            state: crate::localize::track::Propagated {
                lat,
                lon,
                vn_mps: 3.0,
                ve_mps: -4.0,
                sigma_m: 1.5,
                speed_sigma_mps: 0.5,
                velocity_known,
            },
            accuracy_m: 2.0,
            fix,
            fix_age_s: Some(0.4),
            yaw_deg: Some(359.996),
        }
    }

    #[test]
    fn odometry_is_north_east_metres_from_the_origin() {
        let (lat0, lon0) = (46.84, -91.99);
        // 30 m north and 40 m east of the origin, along the geodesic.
        let (lat, lon) = crate::geo::destination(lat0, lon0, 0.0, 30.0);
        let (lat, lon) = crate::geo::destination(lat, lon, 90.0, 40.0);
        let s = sample(lat, lon, true, true);
        let o = odometry(&s, (lat0, lon0));
        assert!(
            (o.x - 30.0).abs() < 0.05 && (o.y - 40.0).abs() < 0.05,
            "{o:?}"
        );
        assert_eq!((o.pose_covariance[0], o.pose_covariance[6]), (4.0, 4.0));
        assert_eq!((o.vx, o.vy), (3.0, -4.0));
        assert_eq!(
            (o.velocity_covariance[0], o.velocity_covariance[6]),
            (0.25, 0.25)
        );
        assert_eq!(o.child_frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!(o.quality, 100);
        let no_vel = odometry(&sample(lat, lon, false, false), (lat0, lon0));
        assert!(no_vel.vx.is_nan() && no_vel.velocity_covariance[0].is_nan());
        assert_eq!(no_vel.quality, 1);
    }

    #[test]
    fn gps_input_says_fix_velocity_and_yaw_as_measured() {
        let now = UNIX_EPOCH + Duration::from_secs(1_704_067_200);
        let s = sample(46.8, -91.9, true, true);
        let g = gps_input(Some(&s), 0, 10, now);
        assert_eq!(g.fix_type, GpsFixType::GPS_FIX_TYPE_3D_FIX);
        assert_eq!((g.lat, g.lon), (468_000_000, -919_000_000));
        assert_eq!(
            (g.vn, g.ve, g.speed_accuracy, g.horiz_accuracy),
            (3.0, -4.0, 0.5, 2.0)
        );
        assert_eq!((g.satellites_visible, g.yaw), (10, 36000));
        assert!(!g
            .ignore_flags
            .contains(GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VEL_HORIZ));
        assert!(g
            .ignore_flags
            .contains(GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VEL_VERT));
        assert_eq!(gps_time(now), (g.time_week, g.time_week_ms));
        // Not a fix: "no fix", no satellites; an unknown velocity is sent as what it is (0
        // with the start's accuracy), never flagged ignored.
        let mut unknown = sample(46.8, -91.9, false, false);
        (
            unknown.state.vn_mps,
            unknown.state.ve_mps,
            unknown.state.speed_sigma_mps,
        ) = (0.0, 0.0, 5.0);
        let g = gps_input(Some(&unknown), 0, 10, now);
        assert_eq!(
            (g.fix_type, g.satellites_visible),
            (GpsFixType::GPS_FIX_TYPE_NO_FIX, 0)
        );
        assert!(!g
            .ignore_flags
            .contains(GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VEL_HORIZ));
        assert_eq!((g.vn, g.speed_accuracy), (0.0, 5.0));
        // No estimate at all: still a message, so the GPS stays present.
        let g = gps_input(None, 1, 10, now);
        assert_eq!(
            (g.fix_type, g.lat, g.gps_id, g.yaw),
            (GpsFixType::GPS_FIX_TYPE_NO_FIX, 0, 1, 0)
        );
        let p = global_position(&sample(46.8, -91.9, false, true), 0);
        assert!(p
            .flags
            .contains(GlobalPositionFlags::GLOBAL_POSITION_UNHEALTHY));
        assert_eq!((p.eph, p.processing_time), (2.0, 0));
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
