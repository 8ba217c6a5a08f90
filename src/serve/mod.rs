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
    pub predicted: Option<(f64, f64)>,
    /// The frame's own fix failed the motion gate (it is not sent to the autopilot).
    pub rejected: bool,
    pub lost: bool,
}

/// A located frame.
#[derive(Debug, Clone)]
pub struct Located {
    /// The frame's own fix, as `locate` reports it.
    pub fix: Fix,
    pub track: Option<TrackState>,
    pub warnings: Vec<String>,
}

impl Located {
    /// The fix's JSON object (that of `locate --format json`), with `track` when tracking.
    pub fn json(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(&self.fix).expect("a fix serialises");
        if let Some(t) = &self.track {
            v["track"] = serde_json::to_value(t).expect("a track state serialises");
        }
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
        let mut o = self.opts.clone();
        o.locate = f.options.clone();
        let plan = self
            .tracking
            .then(|| self.track.plan(self.frames, &frame, &o));
        self.frames += 1;
        let (prior, options) = match &plan {
            Some(p) if p.prior.is_some() => (p.prior, p.options.clone()),
            // No track yet: the frame is located as `locate` locates it.
            _ => (None, f.options.clone()),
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
        let track = plan.map(|p| {
            let tf = self.track.feed(&frame, p, fix.clone(), &o);
            TrackState {
                frame: tf.frame,
                lat: tf.fix.lat,
                lon: tf.fix.lon,
                error_m: tf.fix.error_m,
                predicted: tf.predicted,
                rejected: tf.rejected,
                lost: tf.lost,
            }
        });
        Ok(Located {
            track,
            warnings,
            fix,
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

/// Runs the server until Ctrl-C (then [`Error::Interrupted`]): HTTP and the watched folder
/// on threads of their own, frames located on this one.
pub fn run(mut loc: Locator, opts: ServeOptions, report: Arc<dyn Report>) -> Result<()> {
    opts.track.validate()?;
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
    let uploads = std::env::temp_dir().join(format!("skyfix-serve-{}", std::process::id()));
    std::fs::create_dir_all(&uploads).map_err(|e| Error::Output {
        path: uploads.clone(),
        why: format!("cannot create the upload folder: {e}"),
    })?;
    let shared = Arc::new(Shared {
        queue: queue::Latest::default(),
        stats: Mutex::new(Stats::default()),
        about: about(&loc, warmup_ms),
        report,
        base: opts.track.locate.clone(),
        uploads: uploads.clone(),
        next_upload: AtomicU64::new(0),
        max_upload: opts.max_upload,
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
    if let Some(link) = &link {
        let s = shared.clone();
        let failing = std::sync::atomic::AtomicBool::new(false);
        link.start_heartbeat(move |e| {
            s.stats().mavlink_errors += 1;
            if !failing.swap(true, Ordering::Relaxed) {
                s.report.error(&crate::error::one_line(&e));
            }
        });
    }
    let engine = Engine::new(loc, opts.track, opts.tracking);
    work(&shared, engine, link.as_deref());
    let _ = std::fs::remove_dir_all(&uploads);
    Err(Error::Interrupted)
}

/// The gallery and model served, for `/health` (`warmup_ms`: [`Locator::warm_up`]'s time).
fn about(loc: &Locator, warmup_ms: f64) -> serde_json::Value {
    let mut epochs: Vec<&String> = loc.epoch_mosaics.keys().collect();
    epochs.sort();
    json!({
        "gallery": {"path": loc.db, "tiles": loc.index.len(), "zoom": loc.params.zoom,
                    "spacing_m": loc.params.spacing_m, "epochs": epochs},
        "model": {"id": loc.index.model, "dim": loc.embedder.manifest.dim,
                  "warmup_ms": warmup_ms},
    })
}

/// Locates queued frames until an interruption is asked for.
fn work(shared: &Shared, mut engine: Engine, link: Option<&mavlink::Link>) {
    while !crate::interrupt::requested() {
        let Some(job) = shared.queue.take(Duration::from_millis(200)) else {
            continue;
        };
        let queue_s = job.frame.arrived.elapsed().as_secs_f64();
        match engine.locate(&job.frame) {
            Ok(located) => {
                let json = deliver(shared, &job.frame, &located, link);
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

/// Hands a fix to the report and the flight controller (unless the track rejected it) and
/// counts it; returns its JSON object.
fn deliver(
    shared: &Shared,
    f: &FrameIn,
    l: &Located,
    link: Option<&mavlink::Link>,
) -> serde_json::Value {
    let t0 = Instant::now();
    for w in &l.warnings {
        shared.report.warning(w);
    }
    let json = l.json();
    shared.report.fix(&json);
    let sent = match link {
        Some(link) if !l.rejected() => link.send_fix(&l.fix, f.arrived_at),
        _ => Ok(()),
    };
    let mut st = shared.stats();
    if let Err(e) = sent {
        st.mavlink_errors += 1;
        shared.report.error(&crate::error::one_line(&e));
    }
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

/// Accepts connections, each served on a thread of its own (at most [`MAX_CONNECTIONS`]).
fn accept(listener: TcpListener, shared: Arc<Shared>) {
    let open = Arc::new(AtomicUsize::new(0));
    for stream in listener.incoming() {
        let Ok(mut stream) = stream else {
            continue;
        };
        if open.load(Ordering::SeqCst) >= MAX_CONNECTIONS {
            let busy = Response::error(503, "too many connections");
            let _ = http::write_response(&mut stream, &busy, true);
            continue;
        }
        open.fetch_add(1, Ordering::SeqCst);
        let (s, open) = (shared.clone(), open.clone());
        std::thread::spawn(move || {
            http::serve_connection(stream, s.max_upload, |req| {
                let resp = route(&s, req);
                *s.stats().http.entry(resp.status).or_default() += 1;
                resp
            });
            open.fetch_sub(1, Ordering::SeqCst);
        });
    }
}

/// Answers one request.
fn route(shared: &Shared, req: Request) -> Response {
    let allow = |m: &str| {
        let mut r = Response::error(405, format!("{} takes {m} only", req.path));
        r.headers.push(("Allow", m.to_string()));
        r
    };
    match (req.method.as_str(), req.path.as_str()) {
        ("GET", "/health") => Response::json(200, &shared.stats().health(&shared.about)),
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
    let Some(ext) = sniff(&req.body) else {
        return Response::error(415, "the body is not an image (JPEG, PNG, TIFF or WebP)");
    };
    let n = shared.next_upload.fetch_add(1, Ordering::SeqCst);
    let path = shared.uploads.join(format!("upload-{n}.{ext}"));
    if let Err(e) = std::fs::write(&path, &req.body) {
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
