//! The onboard server (`skyfix serve`): one process that loads the model and the gallery
//! once and locates frames as they come, from HTTP uploads (`POST /locate`) and from a
//! camera's folder (`--watch`), keeping the track (the Kalman filter of
//! [`crate::localize::track`]) across frames. Each fix goes to the caller, to the
//! [`Report`] (the CLI prints JSON lines) and, over MAVLink, to the flight controller.
//!
//! Frames wait in a one-place queue ([`queue::Latest`]): a frame that arrives while another
//! waits replaces it, the older is dropped (an upload gets 503) and counted, so the newest
//! frame is always the next one located.
//!
//! Until the track runs (the first frame, and after a loss) a frame is located exactly as
//! `skyfix locate` locates it with the same options: the first fix of a server equals
//! `locate`'s. While the track runs, the frame is searched around its prediction.

pub mod http;
pub mod mavlink;
pub mod metrics;
pub mod queue;
pub mod stream;
pub mod telemetry;
pub mod watch;

use std::net::{SocketAddr, TcpListener};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime};

use serde::Serialize;
use serde_json::json;

use crate::error::{Error, Result};
use crate::localize::track::{Frame, Track, TrackOptions};
use crate::localize::{Fix, LocateOptions, Locator};
use ::mavlink::dialects::common::MavSeverity;
use http::{Request, Response};
use metrics::{Observed, Stats};

/// Largest capture time a request may give (`time-s`), seconds.
const MAX_TIME_S: f64 = 1e10;
/// Default limit of an upload, bytes.
pub const MAX_UPLOAD: u64 = 64 << 20;
/// Connections served at once; more are answered 503 and closed.
pub const MAX_CONNECTIONS: usize = 16;
/// How long an upload waits for its fix before 504.
const REPLY_TIMEOUT: Duration = Duration::from_secs(120);
/// How often the watched folder is listed.
pub const WATCH_POLL: Duration = Duration::from_millis(50);

/// How the server runs.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// The track's options; `track.locate` holds the query options of every frame (the
    /// caller's strategy included).
    pub track: TrackOptions,
    /// Keep a track across frames (off: every frame alone, as `locate`).
    pub tracking: bool,
    /// Address to serve HTTP on (port 0: any free port, reported by [`Report::listening`]).
    pub http: Option<String>,
    pub watch: Option<PathBuf>,
    pub mavlink: Option<mavlink::LinkOptions>,
    /// The position stream to the flight controller.
    pub stream: stream::StreamOptions,
    /// Added to the autopilot's heading to give the camera's (a camera mounted turned).
    pub camera_yaw_offset_deg: f64,
    /// Largest upload accepted, bytes.
    pub max_upload: u64,
}

/// What the server tells its operator as it runs (the CLI prints it).
pub trait Report: Send + Sync {
    /// The HTTP server is listening at `addr`.
    fn listening(&self, addr: SocketAddr);
    /// The folder `dir` is watched; `skipped` photos were there already.
    fn watching(&self, dir: &std::path::Path, skipped: usize);
    /// A frame was located: the JSON object `POST /locate` answers.
    fn fix(&self, v: &serde_json::Value);
    fn warning(&self, text: &str);
    fn error(&self, text: &str);
}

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

    fn rejected(&self) -> bool {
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
    fn publish(&mut self, l: &Located, arrived: SystemTime) -> stream::Published {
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

/// Why a frame got no fix.
#[derive(Debug)]
enum JobError {
    /// A newer frame replaced it in the queue.
    Dropped,
    Failed(Error),
}

/// An uploaded photo on disk, removed with the job that holds it.
struct Upload(PathBuf);

impl Drop for Upload {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

struct Job {
    frame: FrameIn,
    reply: Option<mpsc::Sender<std::result::Result<serde_json::Value, JobError>>>,
    _upload: Option<Upload>,
}

/// What the threads of a server share.
struct Shared {
    queue: queue::Latest<Job>,
    stats: Mutex<Stats>,
    /// The gallery and model, for `/health`.
    about: serde_json::Value,
    report: Arc<dyn Report>,
    base: LocateOptions,
    uploads: PathBuf,
    next_upload: AtomicU64,
    max_upload: u64,
    /// What the position stream sends from, after the latest frame.
    published: Mutex<Option<stream::Published>>,
    telemetry: Arc<telemetry::Telemetry>,
    link: Option<Arc<mavlink::Link>>,
}

impl Shared {
    fn stats(&self) -> MutexGuard<'_, Stats> {
        self.stats.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queues `job`; the job it replaces is dropped and counted.
    fn submit(&self, job: Job) {
        self.stats().frames_in += 1;
        if let Some(old) = self.queue.put(job) {
            self.stats().frames_dropped += 1;
            if let Some(tx) = old.reply {
                let _ = tx.send(Err(JobError::Dropped));
            }
        }
    }
}

/// Runs the server until Ctrl-C or SIGTERM (a normal stop: the frame in hand is finished):
/// HTTP, the watched folder, the MAVLink stream and its reader on threads of their own,
/// frames located on this one.
pub fn run(mut loc: Locator, opts: ServeOptions, report: Arc<dyn Report>) -> Result<()> {
    opts.track.validate()?;
    opts.stream.validate()?;
    crate::value::number(
        "camera-yaw-offset-deg",
        opts.camera_yaw_offset_deg,
        crate::value::Bound::Incl(-360.0),
        crate::value::Bound::Incl(360.0),
    )?;
    crate::value::count("max-upload-mib", (opts.max_upload >> 20) as usize, 1, 256)?;
    let listener = match &opts.http {
        Some(a) => Some(
            TcpListener::bind(a.as_str())
                .map_err(|e| Error::invalid("http", a, format!("cannot listen: {e}")))?,
        ),
        None => None,
    };
    let watcher = opts.watch.as_deref().map(watch::Watcher::new).transpose()?;
    let link = opts.mavlink.clone().map(mavlink::Link::open).transpose()?;
    // The model meets its query shapes before the first photo does.
    let warmup_ms = loc.warm_up(opts.track.locate.query.rotations)?;
    let uploads = upload_folder()?;
    let shared = Arc::new(Shared {
        queue: queue::Latest::default(),
        stats: Mutex::new(Stats::default()),
        about: about(&loc, warmup_ms),
        report,
        base: opts.track.locate.clone(),
        uploads: uploads.clone(),
        next_upload: AtomicU64::new(0),
        max_upload: opts.max_upload,
        published: Mutex::new(None),
        telemetry: Arc::default(),
        link: link.clone(),
    });
    if let Some(l) = listener {
        let addr = l.local_addr()?;
        shared.report.listening(addr);
        let s = shared.clone();
        std::thread::spawn(move || accept(l, s));
    }
    if let (Some((w, skipped)), Some(dir)) = (watcher, &opts.watch) {
        shared.stats().watch_skipped = skipped as u64;
        shared.report.watching(dir, skipped);
        let s = shared.clone();
        std::thread::spawn(move || watch_folder(w, s));
    }
    let mut engine = Engine::new(loc, opts.track, opts.tracking);
    if let Some(link) = &link {
        start_link(&shared, link, opts.stream);
        engine = engine.with_telemetry(shared.telemetry.clone(), opts.camera_yaw_offset_deg);
    }
    work(&shared, engine);
    let _ = std::fs::remove_dir_all(&uploads);
    if let Some(link) = &link {
        let _ = link.status_text(MavSeverity::MAV_SEVERITY_NOTICE, "skyfix: stopped");
    }
    Ok(())
}

/// Starts what runs on the MAVLink link: the heartbeat, the position stream, the reader
/// of the vehicle's telemetry, and a `STATUSTEXT` that says skyfix is up.
fn start_link(shared: &Arc<Shared>, link: &Arc<mavlink::Link>, o: stream::StreamOptions) {
    let s = shared.clone();
    let failing = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let f = failing.clone();
    link.start_heartbeat(move |e| link_failed(&s, &f, e));
    link.start_reader(shared.telemetry.clone());
    let (s, l, f) = (shared.clone(), link.clone(), failing.clone());
    std::thread::spawn(move || send_stream(&s, &l, o, &f));
    let tiles = shared.about["gallery"]["tiles"].as_u64().unwrap_or(0);
    let text = format!("skyfix: up, {tiles} tiles, {:.0} Hz", o.rate_hz);
    if let Err(e) = link.status_text(MavSeverity::MAV_SEVERITY_INFO, &text) {
        link_failed(shared, &failing, e);
    }
}

/// Counts a failed send; the first of a run of failures is reported.
fn link_failed(shared: &Shared, failing: &std::sync::atomic::AtomicBool, e: Error) {
    shared.stats().mavlink_errors += 1;
    if !failing.swap(true, Ordering::Relaxed) {
        shared.report.error(&crate::error::one_line(&e));
    }
}

/// Sends the position stream until an interruption is asked for: every period the state
/// after the latest frame, propagated to the send time.
fn send_stream(
    shared: &Shared,
    link: &mavlink::Link,
    o: stream::StreamOptions,
    failing: &std::sync::atomic::AtomicBool,
) {
    let mut seen = 0;
    stream::every(o.period(), crate::interrupt::requested, |now| {
        let p = *shared.published.lock().unwrap_or_else(|p| p.into_inner());
        let first = p.is_some_and(|p| p.seq != seen);
        let velocity = shared.telemetry.velocity(Instant::now());
        let sample = p.and_then(|p| {
            seen = p.seq;
            stream::sample(&p, now, &o, velocity, first)
        });
        match link.send_sample(sample.as_ref(), o.satellites, now) {
            Ok(()) => {
                failing.store(false, Ordering::Relaxed);
                shared.stats().streamed(sample.as_ref());
            }
            Err(e) => link_failed(shared, failing, e),
        }
    });
}

/// The folder uploads are kept in while they are located, made empty; the folders of
/// servers that are no longer running (killed before they could remove theirs) are removed.
fn upload_folder() -> Result<PathBuf> {
    let tmp = std::env::temp_dir();
    let proc_fs = std::path::Path::new("/proc/self").exists();
    for e in std::fs::read_dir(&tmp).into_iter().flatten().flatten() {
        let name = e.file_name();
        let pid = name.to_str().and_then(|n| n.strip_prefix("skyfix-serve-"));
        if let Some(pid) = pid.filter(|p| p.parse::<u32>().is_ok()) {
            if proc_fs && !std::path::Path::new("/proc").join(pid).exists() {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
    let uploads = tmp.join(format!("skyfix-serve-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&uploads);
    std::fs::create_dir_all(&uploads).map_err(|e| Error::Output {
        path: uploads.clone(),
        why: format!("cannot create the upload folder: {e}"),
    })?;
    Ok(uploads)
}

/// The gallery and model served, for `/health` (`warmup_ms`: [`Locator::warm_up`]'s time).
fn about(loc: &Locator, warmup_ms: f64) -> serde_json::Value {
    let mut epochs: Vec<&String> = loc.epoch_mosaics.keys().collect();
    epochs.sort();
    json!({
        "version": env!("CARGO_PKG_VERSION"),
        "gallery": {"path": loc.db, "tiles": loc.index.len(), "zoom": loc.params.zoom,
                    "spacing_m": loc.params.spacing_m, "epochs": epochs},
        "model": {"id": loc.index.model, "dim": loc.embedder.manifest.dim,
                  "warmup_ms": warmup_ms},
    })
}

/// Locates queued frames until an interruption is asked for.
fn work(shared: &Shared, mut engine: Engine) {
    while !crate::interrupt::requested() {
        let Some(job) = shared.queue.take(Duration::from_millis(200)) else {
            continue;
        };
        let queue_s = job.frame.arrived.elapsed().as_secs_f64();
        shared.stats().busy_since = Some(Instant::now());
        let result = engine.locate(&job.frame);
        shared.stats().busy_since = None;
        match result {
            Ok(located) => {
                let p = engine.publish(&located, job.frame.arrived_at);
                *shared.published.lock().unwrap_or_else(|p| p.into_inner()) = Some(p);
                let json = deliver(shared, &located);
                let mut st = shared.stats();
                st.observe("queue", queue_s);
                st.observe("total", job.frame.arrived.elapsed().as_secs_f64());
                drop(st);
                if let Some(tx) = job.reply {
                    let _ = tx.send(Ok(json));
                }
            }
            Err(e) => {
                shared.stats().frames_failed += 1;
                let text = crate::error::one_line(&e);
                let at = job.frame.path.display().to_string();
                shared.report.error(&text.replacen(&at, &job.frame.name, 1));
                if let Some(tx) = job.reply {
                    let _ = tx.send(Err(JobError::Failed(e)));
                }
            }
        }
    }
}

/// Compares the frame's position with the autopilot's own GNSS, when it has a fix: the
/// distance goes to `/health` and `/metrics`, and a `STATUSTEXT` warns when it turns
/// larger than [`GNSS_SIGMAS`] sigmas of the two together (a jammed or spoofed receiver,
/// or a wrong visual fix), and again when they agree again.
fn check_gnss(shared: &Shared, l: &Located) {
    let Some(g) = shared.telemetry.gnss(Instant::now()) else {
        return;
    };
    let (lat, lon, sigma) = match &l.track {
        Some(t) => (t.lat, t.lon, t.error_m),
        None => (l.fix.lat, l.fix.lon, l.fix.error_m),
    };
    let distance_m = crate::geo::distance_m(lat, lon, g.lat, g.lon);
    let sigma_m = sigma.hypot(g.sigma_m);
    let agree = distance_m <= GNSS_SIGMAS * sigma_m;
    let was = shared.stats().gnss.replace(metrics::GnssCheck {
        distance_m,
        sigma_m,
        agree,
    });
    if was.is_none_or(|w| w.agree) != agree {
        let text = if agree {
            format!("skyfix: GNSS agrees again ({distance_m:.0} m)")
        } else {
            format!("skyfix: GNSS {distance_m:.0} m off visual fix")
        };
        shared.report.warning(&text);
        if let Some(link) = &shared.link {
            let severity = if agree {
                MavSeverity::MAV_SEVERITY_NOTICE
            } else {
                MavSeverity::MAV_SEVERITY_WARNING
            };
            let _ = link.status_text(severity, &text);
        }
    }
}

/// Sigmas of the visual fix and the GNSS together beyond which they disagree.
const GNSS_SIGMAS: f64 = 3.0;

/// Hands a fix to the report (the position stream sends it on) and counts it; tells the
/// pilot when the track was lost or recovered; returns its JSON object.
fn deliver(shared: &Shared, l: &Located) -> serde_json::Value {
    let t0 = Instant::now();
    for w in &l.warnings {
        shared.report.warning(w);
    }
    let json = l.json();
    shared.report.fix(&json);
    if let (Some(link), Some(event)) = (&shared.link, l.event) {
        let (severity, text) = match event {
            TrackEvent::Lost => (
                MavSeverity::MAV_SEVERITY_WARNING,
                "skyfix: track lost, searching",
            ),
            TrackEvent::Recovered => (MavSeverity::MAV_SEVERITY_NOTICE, "skyfix: track recovered"),
        };
        if link.status_text(severity, text).is_err() {
            shared.stats().mavlink_errors += 1;
        }
    }
    check_gnss(shared, l);
    let mut st = shared.stats();
    st.located(Observed {
        refined: l.fix.refined,
        rejected: l.rejected(),
        lost: l.track.as_ref().is_some_and(|t| t.lost),
        lat: l.fix.lat,
        lon: l.fix.lon,
        error_m: l.fix.error_m,
    });
    let (s, p) = (&l.fix.stages_ms, &l.fix.stages_ms.prep);
    for (stage, ms) in [
        ("read", p.read),
        ("exif", p.exif),
        ("decode", p.decode),
        ("warp", p.warp),
        ("embed", s.embed),
        ("scan", s.scan),
        ("fuse", s.fuse),
        ("rerank", s.rerank),
        ("refine", s.refine),
    ] {
        st.observe(stage, ms / 1000.0);
    }
    st.observe("output", t0.elapsed().as_secs_f64());
    json
}

/// Connections beyond [`MAX_CONNECTIONS`] still served for `/health` and `/metrics`.
const SPARE_CONNECTIONS: usize = 8;
/// How long a spare connection's request may take to arrive.
const SPARE_HEAD_TIME: Duration = Duration::from_secs(2);

/// Accepts connections, each served on a thread of its own (at most [`MAX_CONNECTIONS`]);
/// beyond them a few more are answered for status only (`/health`, `/metrics`), so that a
/// server whose upload slots are all taken still says how it is; the rest get 503.
fn accept(listener: TcpListener, shared: Arc<Shared>) {
    let open = Arc::new(AtomicUsize::new(0));
    let spare = Arc::new(AtomicUsize::new(0));
    for stream in listener.incoming() {
        let Ok(mut stream) = stream else {
            continue;
        };
        let (s, open, spare) = (shared.clone(), open.clone(), spare.clone());
        if open.load(Ordering::SeqCst) < MAX_CONNECTIONS {
            open.fetch_add(1, Ordering::SeqCst);
            std::thread::spawn(move || {
                http::serve_connection(stream, s.max_upload, |req| answer(&s, req));
                open.fetch_sub(1, Ordering::SeqCst);
            });
        } else if spare.load(Ordering::SeqCst) < SPARE_CONNECTIONS {
            spare.fetch_add(1, Ordering::SeqCst);
            std::thread::spawn(move || {
                http::serve_spare(stream, SPARE_HEAD_TIME, &busy(), |req| {
                    if req.method == "GET" && matches!(req.path.as_str(), "/health" | "/metrics") {
                        answer(&s, req)
                    } else {
                        *s.stats().http.entry(503).or_default() += 1;
                        busy()
                    }
                });
                spare.fetch_sub(1, Ordering::SeqCst);
            });
        } else {
            let _ = http::write_response(&mut stream, &busy(), true);
        }
    }
}

/// The answer to a request beyond the server's connections.
fn busy() -> Response {
    let mut r = Response::error(503, "too many connections");
    r.headers.push(("Retry-After", "1".into()));
    r
}

/// Routes a request and counts its answer.
fn answer(shared: &Shared, req: Request) -> Response {
    let resp = route(shared, req);
    *shared.stats().http.entry(resp.status).or_default() += 1;
    resp
}

/// Answers one request.
fn route(shared: &Shared, req: Request) -> Response {
    let allow = |m: &str| {
        let mut r = Response::error(405, format!("{} takes {m} only", req.path));
        r.headers.push(("Allow", m.to_string()));
        r
    };
    match (req.method.as_str(), req.path.as_str()) {
        ("GET", "/health") => {
            let st = shared.stats();
            // A worker stuck on one frame is not healthy: a supervisor may restart it.
            let status = if st.stuck_s().is_some() { 503 } else { 200 };
            Response::json(status, &st.health(&shared.about))
        }
        ("GET", "/metrics") => Response::text(
            200,
            "text/plain; version=0.0.4",
            shared.stats().prometheus(),
        ),
        ("POST", "/locate") => post_locate(shared, req),
        (_, "/health" | "/metrics") => allow("GET"),
        (_, "/locate") => allow("POST"),
        (_, p) => Response::error(
            404,
            format!("no route {p} (GET /health, GET /metrics, POST /locate)"),
        ),
    }
}

/// The image format of `bytes` from its signature, as a file extension.
fn sniff(bytes: &[u8]) -> Option<&'static str> {
    match bytes {
        [0xFF, 0xD8, 0xFF, ..] => Some("jpg"),
        [0x89, b'P', b'N', b'G', ..] => Some("png"),
        [b'I', b'I', 42, 0, ..] | [b'M', b'M', 0, 42, ..] => Some("tif"),
        [b'R', b'I', b'F', b'F', _, _, _, _, b'W', b'E', b'B', b'P', ..] => Some("webp"),
        _ => None,
    }
}

/// The HTTP status of a frame's error: the photo or a value at fault is the client's.
fn status_of(e: &Error) -> u16 {
    match e {
        Error::InvalidValue { .. } => 400,
        Error::Image { .. } | Error::NotFound(_) => 422,
        _ => 500,
    }
}

/// `POST /locate`: the body is the photo; the answer is its fix.
fn post_locate(shared: &Shared, req: Request) -> Response {
    let arrived = (Instant::now(), SystemTime::now());
    let (options, name, time_s) = match request_options(&shared.base, &req.query) {
        Ok(v) => v,
        Err(e) => return Response::error(status_of(&e), crate::error::one_line(&e)),
    };
    if req.body.is_empty() {
        return Response::error(400, "empty body: POST the photo's bytes");
    }
    // A form upload (`curl -F file=@photo.jpg`): its file part is the photo.
    let content_type = req.header("content-type").unwrap_or_default();
    let photo = match http::multipart_file(content_type, &req.body) {
        Some(p) => p,
        None if content_type.to_ascii_lowercase().starts_with("multipart/") => {
            return Response::error(400, "a multipart body without a file part: send the photo as one (-F file=@photo.jpg) or as the body (--data-binary @photo.jpg)");
        }
        None => &req.body[..],
    };
    let Some(ext) = sniff(photo) else {
        return Response::error(415, "the body is not an image (JPEG, PNG, TIFF or WebP): POST the photo's bytes (curl --data-binary @photo.jpg) or a form with it (curl -F file=@photo.jpg)");
    };
    let n = shared.next_upload.fetch_add(1, Ordering::SeqCst);
    let path = shared.uploads.join(format!("upload-{n}.{ext}"));
    if let Err(e) = std::fs::write(&path, photo) {
        return Response::error(500, format!("cannot store the upload: {e}"));
    }
    let (tx, rx) = mpsc::channel();
    shared.submit(Job {
        frame: FrameIn {
            path: path.clone(),
            name,
            options,
            time_s,
            arrived: arrived.0,
            arrived_at: arrived.1,
        },
        reply: Some(tx),
        _upload: Some(Upload(path.clone())),
    });
    let at = path.display().to_string();
    match rx.recv_timeout(REPLY_TIMEOUT) {
        Ok(Ok(json)) => Response::json(200, &json),
        Ok(Err(JobError::Dropped)) => {
            let mut r = Response::error(
                503,
                "dropped: a newer frame arrived before this one was located",
            );
            r.headers.push(("Retry-After", "0".into()));
            r
        }
        Ok(Err(JobError::Failed(e))) => {
            let text = crate::error::one_line(&e).replacen(&at, "upload", 1);
            Response::error(status_of(&e), text)
        }
        Err(_) => Response::error(504, "no fix in time"),
    }
}

/// The query options of one upload: `base` with the request's parameters (named as the
/// flags: `near`, `radius-m`, `heading-deg`, `altitude-m`, `footprint-m`, `hfov-deg`),
/// its name (`name`) and capture time (`time-s`, seconds: at most `MAX_TIME_S` either side of
/// 0, a UNIX time before the year 2286), each checked like its flag.
fn request_options(
    base: &LocateOptions,
    query: &[(String, String)],
) -> Result<(LocateOptions, String, Option<f64>)> {
    use crate::value::{number, positive, Bound};
    let mut o = base.clone();
    let (mut name, mut time_s) = ("upload".to_string(), None);
    for (k, v) in query {
        let num = |flag: &'static str| -> Result<f64> {
            let x = v
                .parse::<f64>()
                .map_err(|_| Error::invalid(flag, v, "is not a number"))?;
            number(flag, x, Bound::Open, Bound::Open)
        };
        match k.as_str() {
            "name" if v.is_empty() || v.len() > 4096 || v.chars().any(char::is_control) => {
                return Err(Error::invalid("name", v.escape_debug(), "must be 1..=4096 characters without control characters"));
            }
            "name" => name = v.clone(),
            "near" => {
                let p: Vec<&str> = v.split(',').collect();
                let [lat, lon] = p[..] else {
                    return Err(Error::invalid("near", v, "expected LAT,LON"));
                };
                let n = |s: &str| s.trim().parse::<f64>().map_err(|_| Error::invalid("near", v, "expected LAT,LON"));
                o.near = Some((n(lat)?, n(lon)?));
            }
            "radius-m" => o.radius_m = num("radius-m")?,
            "heading-deg" => o.query.heading_deg = Some(num("heading-deg")?),
            "altitude-m" => o.query.altitude_m = Some(num("altitude-m")?),
            "hfov-deg" => o.query.hfov_deg = Some(num("hfov-deg")?),
            "footprint-m" => o.query.footprint_m = Some(positive("footprint-m", num("footprint-m")?)?),
            "time-s" => {
                let t = num("time-s")?;
                time_s = Some(number("time-s", t, Bound::Incl(-MAX_TIME_S), Bound::Incl(MAX_TIME_S))?);
            }
            _ => {
                return Err(Error::invalid(
                    "query parameter",
                    k,
                    "unknown (name, near, radius-m, heading-deg, altitude-m, footprint-m, hfov-deg, time-s)",
                ))
            }
        }
    }
    o.validate()?;
    Ok((o, name, time_s))
}

/// Polls the watched folder: of the photos that became complete since the last poll, the
/// newest is queued and the others are dropped (stale frames).
fn watch_folder(mut w: watch::Watcher, shared: Arc<Shared>) {
    let mut failing = false;
    loop {
        std::thread::sleep(WATCH_POLL);
        let mut ready = match w.poll() {
            Ok(r) => {
                failing = false;
                r
            }
            Err(e) => {
                if !std::mem::replace(&mut failing, true) {
                    shared.report.error(&crate::error::one_line(&e));
                }
                continue;
            }
        };
        let Some(newest) = ready.pop() else {
            continue;
        };
        let stale = ready.len() as u64;
        let mut st = shared.stats();
        st.frames_in += stale;
        st.frames_dropped += stale;
        drop(st);
        shared.submit(Job {
            frame: FrameIn {
                name: newest.path.display().to_string(),
                path: newest.path,
                options: shared.base.clone(),
                time_s: None,
                arrived: Instant::now(),
                arrived_at: newest.modified,
            },
            reply: None,
            _upload: None,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_parameters_are_checked_like_flags() {
        let base = LocateOptions::default();
        let q = |pairs: &[(&str, &str)]| {
            let v: Vec<(String, String)> = pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect();
            request_options(&base, &v)
        };
        let (o, name, t) =
            q(&[("name", "a.jpg"), ("near", "50.8,-0.1"), ("time-s", "12")]).unwrap();
        assert_eq!(
            (name.as_str(), t, o.near),
            ("a.jpg", Some(12.0), Some((50.8, -0.1)))
        );
        for (bad, flag) in [
            (("radius-m", "-1"), "radius-m"),
            (("altitude-m", "nan"), "altitude-m"),
            (("hfov-deg", "180"), "hfov-deg"),
            (("near", "91,0"), "near"),
            (("footprint-m", "0"), "footprint-m"),
            (("colour", "red"), "query parameter"),
            (("time-s", "1e300"), "time-s"),
            (("time-s", "-2e10"), "time-s"),
            (("name", "a\nb"), "name"),
        ] {
            let e = q(&[bad]).unwrap_err();
            assert_eq!(e.exit_code(), 2);
            assert!(e.to_string().contains(flag), "{e}");
        }
    }

    #[test]
    fn images_are_told_by_their_signature() {
        assert_eq!(sniff(&[0xFF, 0xD8, 0xFF, 0xE1]), Some("jpg"));
        assert_eq!(sniff(b"\x89PNG\r\n"), Some("png"));
        assert_eq!(sniff(b"RIFF\0\0\0\0WEBPVP8 "), Some("webp"));
        assert_eq!(sniff(b"hello"), None);
    }
}
