use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use super::common::{QueryArgs, SearchArgs};
use skyfix::localize::track::TrackOptions;
use skyfix::serve::mavlink::{Autopilot, LinkOptions};
use skyfix::serve::stream::StreamOptions;
use skyfix::serve::CameraMount;
use skyfix::serve::{Report, ServeOptions};
use skyfix::value::{count, positive};
use skyfix::Result;

/// `skyfix serve`
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub q: QueryArgs,
    #[command(flatten)]
    search: SearchArgs,
    /// Address for HTTP (port 0: any free port); the address is printed on stderr.
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:8080")]
    http: String,
    /// No HTTP server (with --watch).
    #[arg(long)]
    no_http: bool,
    /// Folder a camera writes photos into: each new complete photo is located.
    #[arg(long, value_name = "DIR")]
    watch: Option<PathBuf>,
    /// Stream positions to the flight controller and read its telemetry: udpout:HOST:PORT,
    /// udpin:ADDR:PORT (replies to whoever sends), tcpout:HOST:PORT, tcpin:ADDR:PORT (waits
    /// for mavlink-router or MAVProxy; both TCP forms reconnect) or serial:DEVICE:BAUD.
    #[arg(long, value_name = "URL")]
    mavlink: Option<String>,
    /// Position messages per second, whatever the frame rate (1-50; ArduPilot holds a GPS
    /// healthy only at 5 Hz or more). Between frames the track is propagated to each
    /// message's time.
    #[arg(long, default_value_t = 5.0, value_name = "HZ")]
    rate_hz: f64,
    /// Oldest accepted fix the stream still sends as a 3D fix, seconds; then "no fix".
    #[arg(long, default_value_t = 3.0, value_name = "S")]
    max_fix_age_s: f64,
    /// Largest propagated accuracy (1-sigma, fit and map) sent as a 3D fix, metres.
    #[arg(long, default_value_t = 30.0, value_name = "M")]
    max_accuracy_m: f64,
    /// satellites_visible of a 3D fix in GPS_INPUT. 0 (the default) claims none: clear bit 0
    /// of ArduPilot's EK3_GPS_CHECK (or set it to 0), which then also doubles its GPS noise.
    #[arg(long, default_value_t = 0, value_name = "N")]
    satellites: usize,
    /// Added to the autopilot's heading to give the camera's top edge, degrees (for frames
    /// without a heading of their own).
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "DEG",
        allow_hyphen_values = true
    )]
    camera_yaw_offset_deg: f64,
    /// How the camera is carried: gimbal (held level, or the frame's own XMP gimbal pitch)
    /// or fixed (under the airframe: frames without a look of their own take it from the
    /// autopilot's ATTITUDE pitch and roll, turned by --camera-yaw-offset-deg, and are fixed
    /// at the camera's nadir).
    #[arg(long, value_parser = super::named::<CameraMount>(), default_value = "gimbal")]
    camera_mount: CameraMount,
    /// The flight stack and its message: ardupilot (GPS_INPUT), px4 (GLOBAL_POSITION_SENSOR)
    /// or px4-odometry (ODOMETRY from the first fix, sent as SET_GPS_GLOBAL_ORIGIN).
    #[arg(long, value_parser = super::named::<Autopilot>(), default_value = "ardupilot")]
    autopilot: Autopilot,
    /// GPS instance fed (GPS_INPUT gps_id: 0 for GPS1_TYPE=14, 1 for GPS2_TYPE=14).
    #[arg(long, default_value_t = 0)]
    gps_id: usize,
    /// MAVLink system id to send as (the vehicle's).
    #[arg(long, default_value_t = 1)]
    system_id: usize,
    /// Smallest neighbour window around the track's prediction, metres.
    #[arg(long = "window-m", alias = "track-window-m", default_value_t = 60.0)]
    track_window_m: f64,
    /// Acceleration noise of the track's constant-velocity model, m/s^2.
    #[arg(long, default_value_t = 0.5)]
    accel: f64,
    /// Consecutive rejected fixes after which the track is lost.
    #[arg(long, default_value_t = 2)]
    max_misses: usize,
    /// Locate every frame on its own, without a track.
    #[arg(long)]
    no_track: bool,
    /// Largest upload accepted, MiB (a larger one is refused before it is read).
    #[arg(long, default_value_t = 64)]
    max_upload_mib: usize,
}

/// Fixes as JSON lines on stdout, the rest on stderr. A closed stdout stops the lines,
/// not the server: the flight controller still gets its fixes.
struct Printer {
    stdout_open: AtomicBool,
}

impl Report for Printer {
    fn listening(&self, addr: SocketAddr) {
        eprintln!("skyfix serve: listening on http://{addr}");
    }

    fn watching(&self, dir: &std::path::Path, skipped: usize) {
        eprintln!(
            "skyfix serve: watching {} ({skipped} photos already there are skipped)",
            dir.display()
        );
    }

    fn fix(&self, v: &serde_json::Value) {
        if self.stdout_open.load(Ordering::Relaxed) && outln!("{v}").is_err() {
            self.stdout_open.store(false, Ordering::Relaxed);
            eprintln!("warning: stdout is closed: fixes are no longer printed (serving goes on)");
        }
    }

    fn warning(&self, text: &str) {
        eprintln!("warning: {text}");
    }

    fn error(&self, text: &str) {
        eprintln!("error: {text}");
    }
}

impl Args {
    fn options(&self) -> Result<ServeOptions> {
        let mut locate = self.q.options()?;
        self.search.apply(&mut locate)?;
        positive("window-m", self.track_window_m)?;
        let track = TrackOptions {
            locate,
            window_m: self.track_window_m,
            accel_mps2: self.accel,
            max_misses: self.max_misses,
        };
        track.validate()?;
        count("max-upload-mib", self.max_upload_mib, 1, 256)?;
        let mavlink = match &self.mavlink {
            Some(url) => Some(LinkOptions {
                url: url.clone(),
                autopilot: self.autopilot,
                system_id: count("system-id", self.system_id, 1, 255)? as u8,
                gps_id: count("gps-id", self.gps_id, 0, 9)? as u8,
            }),
            None => None,
        };
        if self.no_http && self.watch.is_none() {
            return Err(skyfix::Error::invalid(
                "no-http",
                "",
                "needs --watch: the server would have no input",
            ));
        }
        let opts = ServeOptions {
            track,
            tracking: !self.no_track,
            http: (!self.no_http).then(|| self.http.clone()),
            watch: self.watch.clone(),
            mavlink,
            stream: StreamOptions {
                rate_hz: self.rate_hz,
                max_fix_age_s: self.max_fix_age_s,
                max_accuracy_m: self.max_accuracy_m,
                satellites: count("satellites", self.satellites, 0, 255)? as u8,
                accel_mps2: self.accel,
            },
            camera_yaw_offset_deg: self.camera_yaw_offset_deg,
            camera_mount: self.camera_mount,
            max_upload: (self.max_upload_mib as u64) << 20,
        };
        opts.stream.validate()?;
        Ok(opts)
    }
}

pub fn run(a: Args) -> Result<()> {
    let opts = a.options()?;
    let report = Arc::new(Printer {
        stdout_open: AtomicBool::new(true),
    });
    if skyfix::catalog::is_catalog(&a.q.db) {
        let (frames, loc) =
            skyfix::catalog::assemble::CatalogFrames::open(&a.q.db, a.q.model.as_deref())?;
        skyfix::serve::run_catalog(loc, frames, opts, report)?;
    } else {
        skyfix::serve::run(a.q.locator()?, opts, report)?;
    }
    eprintln!("skyfix serve: stopped");
    Ok(())
}
