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

mod engine;
pub(crate) mod http;
pub mod mavlink;
pub(crate) mod metrics;
pub(crate) mod queue;
mod routes;
pub mod stream;
pub mod telemetry;
pub(crate) mod watch;

use std::net::{SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime};

use serde::Serialize;
use serde_json::json;

use crate::catalog::assemble::CatalogFrames;
use crate::error::{Error, Result};
use crate::localize::track::{Frame, Track, TrackOptions};
use crate::localize::{Fix, LocateOptions, Locator};
use ::mavlink::dialects::common::MavSeverity;
pub use engine::{Engine, FrameIn, Located, TrackEvent, TrackState};
use http::{Request, Response};
use metrics::{Observed, Stats};
use routes::accept;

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
    /// How the camera is carried: on a gimbal that holds it level, or fixed to the airframe
    /// (then the autopilot's pitch and roll say where it looks).
    pub camera_mount: CameraMount,
    /// Largest upload accepted, bytes.
    pub max_upload: u64,
}

/// How the camera is carried.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CameraMount {
    /// On a gimbal holding it level (straight down), or a photo's own gimbal pitch.
    #[default]
    Gimbal,
    /// Fixed under the airframe, its top edge `camera_yaw_offset_deg` clockwise from the
    /// nose: it looks where the vehicle's pitch and roll lean it.
    Fixed,
}

crate::named_enum!(CameraMount { Gimbal => "gimbal", Fixed => "fixed" });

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
pub fn run(loc: Locator, opts: ServeOptions, report: Arc<dyn Report>) -> Result<()> {
    run_on(loc, None, opts, report)
}

/// [`run`] through a catalog: each frame's search is assembled from its shards
/// ([`CatalogFrames`]), `loc` (on its first shard) moved from assembly to assembly.
pub fn run_catalog(
    loc: Locator,
    frames: CatalogFrames,
    opts: ServeOptions,
    report: Arc<dyn Report>,
) -> Result<()> {
    run_on(loc, Some(frames), opts, report)
}

fn run_on(
    mut loc: Locator,
    frames: Option<CatalogFrames>,
    opts: ServeOptions,
    report: Arc<dyn Report>,
) -> Result<()> {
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
        about: about(&loc, frames.as_ref().map(CatalogFrames::about), warmup_ms),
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
    engine.catalog = frames;
    if let Some(link) = &link {
        start_link(&shared, link, opts.stream);
        engine = engine.with_telemetry(
            shared.telemetry.clone(),
            opts.camera_yaw_offset_deg,
            opts.camera_mount,
        );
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

/// The gallery and model served, for `/health` (`warmup_ms`: [`Locator::warm_up`]'s time;
/// `catalog`: the catalog's path and tiles, when one is served).
fn about(loc: &Locator, catalog: Option<(&Path, u64)>, warmup_ms: f64) -> serde_json::Value {
    let mut epochs: Vec<&String> = loc.epoch_mosaics.keys().collect();
    epochs.sort();
    let (path, tiles) = catalog.unwrap_or((loc.gallery_path(), loc.index.len() as u64));
    json!({
        "version": env!("CARGO_PKG_VERSION"),
        "gallery": {"path": path, "tiles": tiles, "zoom": loc.params.zoom,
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
