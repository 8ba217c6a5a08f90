//! `skyfix serve` on a free localhost port with the Brighton gallery (uploads answered like
//! `locate`, the track kept like `track`, bad requests refused, a watched folder with half-written and stale photos) and
//! `skyfix geotag` read back (CSV, ODM geo.txt, EXIF of the copies through GDAL).

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::util::{self, Env};

/// A running `skyfix serve`, killed on drop; its stdout lines and stderr are collected.
pub(crate) struct Server {
    child: Child,
    addr: String,
    out: Arc<Mutex<Vec<String>>>,
    err: Arc<Mutex<String>>,
}

impl Server {
    /// Starts `skyfix serve --db DB --http 127.0.0.1:0 ARGS` (any free port) and waits (up
    /// to 120 s) for its ready line on stderr.
    pub(crate) fn start(env: &Env, db: &Path, args: &[&str]) -> Server {
        let mut a = vec![
            "serve",
            "--db",
            db.to_str().unwrap(),
            "--http",
            "127.0.0.1:0",
        ];
        a.extend(args);
        let mut child = env
            .cmd(&a)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn skyfix serve");
        let out = Arc::new(Mutex::new(Vec::new()));
        let err = Arc::new(Mutex::new(String::new()));
        let (o, e) = (out.clone(), err.clone());
        let stdout = child.stdout.take().unwrap();
        std::thread::spawn(move || {
            for l in BufReader::new(stdout).lines().map_while(Result::ok) {
                o.lock().unwrap().push(l);
            }
        });
        let stderr = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            for l in BufReader::new(stderr).lines().map_while(Result::ok) {
                let mut e = e.lock().unwrap();
                e.push_str(&l);
                e.push('\n');
            }
        });
        let mut srv = Server {
            child,
            addr: String::new(),
            out,
            err,
        };
        let ready = util::wait_until(&mut srv.child, || {
            let e = srv.err.lock().unwrap();
            e.contains("listening on http://") || e.contains("watching ")
        });
        let text = srv.err.lock().unwrap().clone();
        assert!(ready, "serve did not start: {text}");
        srv.addr = text
            .split("listening on http://")
            .nth(1)
            .map(|s| s.lines().next().unwrap().to_string())
            .unwrap_or_default();
        srv
    }

    /// One request on its own connection: (status, body).
    pub(crate) fn request(&self, method: &str, target: &str, body: &[u8]) -> (u16, String) {
        let mut s = TcpStream::connect(&self.addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(180))).unwrap();
        let head = format!(
            "{method} {target} HTTP/1.1\r\nHost: test\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
            body.len()
        );
        s.write_all(head.as_bytes()).unwrap();
        s.write_all(body).unwrap();
        let mut resp = Vec::new();
        s.read_to_end(&mut resp).unwrap();
        parse_response(&resp)
    }

    /// `POST /locate?QUERY` of `photo`: (status, JSON body).
    pub(crate) fn locate(&self, photo: &Path, query: &str) -> (u16, Value) {
        let bytes = std::fs::read(photo).unwrap();
        let (status, body) = self.request("POST", &format!("/locate?{query}"), &bytes);
        let v = serde_json::from_str(&body).unwrap_or_else(|e| panic!("{body}: {e}"));
        (status, v)
    }

    pub(crate) fn health(&self) -> Value {
        let (status, body) = self.request("GET", "/health", b"");
        assert_eq!(status, 200, "{body}");
        serde_json::from_str(&body).unwrap()
    }

    fn lines(&self) -> Vec<Value> {
        let out = self.out.lock().unwrap();
        out.iter()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }

    /// The JSON lines once there are `n` of them: a line is printed beside the HTTP
    /// answer, and the reader thread may see it a moment after the answer arrived.
    fn lines_at_least(&self, n: usize) -> Vec<Value> {
        let t0 = Instant::now();
        loop {
            let lines = self.lines();
            if lines.len() >= n || t0.elapsed() > Duration::from_secs(30) {
                return lines;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn parse_response(resp: &[u8]) -> (u16, String) {
    let text = String::from_utf8_lossy(resp).into_owned();
    let status = text
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no status in {text:?}"));
    let body = text.split_once("\r\n\r\n").map(|(_, b)| b).unwrap_or("");
    (status, body.to_string())
}

/// A query value with the characters the server's query syntax gives meaning escaped.
fn enc(s: &str) -> String {
    s.chars()
        .map(|c| match c {
            '%' | '&' | '=' | '+' | ' ' | '#' | '?' => format!("%{:02X}", c as u32),
            c => c.to_string(),
        })
        .collect()
}

pub(crate) fn photo(n: u32) -> PathBuf {
    util::data(&format!("brighton_beach/drone/DJI_00{n}.JPG"))
}

/// `v` without the fields that differ between runs (timings) or that `locate` lacks.
fn comparable(v: &Value) -> Value {
    let mut v = v.clone();
    let o = v.as_object_mut().unwrap();
    o.remove("track");
    o.remove("stages_ms");
    if let Some(r) = o.get_mut("refinement").and_then(Value::as_object_mut) {
        r.remove("ms");
    }
    v
}

/// A flight CSV listing `photos` in order.
fn flight_csv(env: &Env, photos: &[PathBuf]) -> PathBuf {
    let list = env.path("flight.csv");
    let rows: Vec<String> = photos.iter().map(|p| p.display().to_string()).collect();
    std::fs::write(&list, rows.join("\n")).unwrap();
    list
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn serve_answers_like_locate_and_keeps_the_track_like_track() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let db_s = db.display().to_string();
    let photos: Vec<PathBuf> = [23, 24, 25].into_iter().map(photo).collect();
    let srv = Server::start(&env, &db, &[]);
    // The same photos through `track` (capture order) and the first through `locate`.
    let list = flight_csv(&env, &photos);
    let tracked = env.json_lines(&[
        "track",
        "--db",
        &db_s,
        "--flight",
        list.to_str().unwrap(),
        "--json",
    ]);
    let first = tracked[0]["image"].as_str().unwrap().to_string();
    let located = env.json_lines(&["locate", "--db", &db_s, "--json", &first]);
    let mut answers = Vec::new();
    for t in &tracked {
        let p = t["image"].as_str().unwrap();
        let (status, v) = srv.locate(Path::new(p), &format!("name={}", enc(p)));
        assert_eq!(status, 200, "{v}");
        answers.push(v);
    }
    // The first frame is located exactly as `locate` locates it.
    assert_eq!(comparable(&answers[0]), comparable(&located[0]));
    // Every frame: its own fix is track's measurement, its track state track's estimate.
    for (a, t) in answers.iter().zip(&tracked) {
        let m = &t["measured"];
        assert!((f(&a["lat"]) - f(&m[0])).abs() < 1e-9, "{a} vs {t}");
        assert!((f(&a["lon"]) - f(&m[1])).abs() < 1e-9);
        let s = &a["track"];
        for k in ["lat", "lon", "error_m"] {
            assert!((f(&s[k]) - f(&t[k])).abs() < 1e-9, "{k}: {s} vs {t}");
        }
        assert_eq!((&s["rejected"], &s["lost"]), (&t["rejected"], &t["lost"]));
        // The prediction as an object too, beside the first spelling.
        match s["predicted"].as_array() {
            Some(p) => assert_eq!(
                (&s["predicted_at"]["lat"], &s["predicted_at"]["lon"]),
                (&p[0], &p[1])
            ),
            None => assert!(s["predicted_at"].is_null(), "{s}"),
        }
    }
    assert!(
        answers[1]["track"]["predicted_at"].is_object(),
        "{}",
        answers[1]
    );
    assert_eq!(answers[1]["prior"]["source"], "track");
    // The same objects were printed as JSON lines.
    let lines = srv.lines_at_least(3);
    assert_eq!(lines.len(), 3);
    assert_eq!(comparable(&lines[2]), comparable(&answers[2]));
    let h = srv.health();
    assert_eq!(h["frames"]["in"], 3);
    assert_eq!(h["frames"]["out"], 3);
    assert_eq!(h["frames"]["dropped"], 0);
    assert_eq!(h["gallery"]["tiles"], 854);
    assert_eq!(h["version"], env!("CARGO_PKG_VERSION"));
    // The model ran on its query shapes before the first photo came.
    assert!(f(&h["model"]["warmup_ms"]) > 0.0, "{}", h["model"]);
    assert!(f(&h["last_fix_age_s"]) < 600.0);
    let (status, metrics) = srv.request("GET", "/metrics", b"");
    assert_eq!(status, 200);
    for stage in [
        "queue", "read", "exif", "decode", "warp", "embed", "scan", "fuse", "rerank", "refine",
        "output", "total",
    ] {
        let line = format!("skyfix_stage_seconds_count{{stage=\"{stage}\"}} 3");
        assert!(metrics.contains(&line), "{line} in {metrics}");
    }
    let refined = answers.iter().filter(|a| a["refined"] == true).count();
    let line = format!("skyfix_fixes_total{{kind=\"refined\"}} {refined}");
    assert!(metrics.contains(&line), "{metrics}");
}

#[test]
fn serve_refuses_bad_requests_and_keeps_running() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let srv = Server::start(&env, &db, &["--max-upload-mib", "1"]);
    let error = |(status, body): (u16, String)| {
        let v: Value = serde_json::from_str(&body).unwrap_or_else(|e| panic!("{body}: {e}"));
        assert!(v["error"].is_string(), "{body}");
        status
    };
    assert_eq!(error(srv.request("POST", "/locate", b"not an image")), 415);
    assert_eq!(error(srv.request("POST", "/locate", b"")), 400);
    assert_eq!(error(srv.request("GET", "/nowhere", b"")), 404);
    assert_eq!(error(srv.request("GET", "/locate", b"")), 405);
    let truncated = std::fs::read(photo(23)).unwrap()[..4000].to_vec();
    assert_eq!(error(srv.request("POST", "/locate", &truncated)), 422);
    let jpeg = std::fs::read(photo(23)).unwrap();
    let bad = srv.request("POST", "/locate?radius-m=-1", &jpeg);
    assert!(bad.1.contains("radius-m"), "{}", bad.1);
    assert_eq!(error(bad), 400);
    assert_eq!(error(srv.request("POST", "/locate?colour=red", &jpeg)), 400);
    // A capture time that would poison the track (1e300 s) or is not a number.
    for t in ["1e300", "nan", "-inf"] {
        let bad = srv.request("POST", &format!("/locate?time-s={t}"), &jpeg);
        assert!(bad.1.contains("time-s"), "{}", bad.1);
        assert_eq!(error(bad), 400);
    }
    // Over the limit: refused on the head alone, before a byte of the body is sent.
    let mut s = TcpStream::connect(&srv.addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let head = "POST /locate HTTP/1.1\r\nHost: t\r\nContent-Length: 2000000\r\nExpect: 100-continue\r\n\r\n";
    s.write_all(head.as_bytes()).unwrap();
    let mut resp = Vec::new();
    s.read_to_end(&mut resp).unwrap();
    assert_eq!(error(parse_response(&resp)), 413);
    // A client that sends the body anyway gets the same answer.
    let big = vec![0xFFu8; 2_000_000];
    assert_eq!(error(srv.request("POST", "/locate", &big)), 413);
    // curl's usual upload, a form with the file (multipart/form-data), is located like the
    // raw body.
    let url = format!("http://{}/locate", srv.addr);
    let form = std::process::Command::new("curl")
        .args(["-s", "-F"])
        .arg(format!("file=@{}", photo(23).display()))
        .arg(&url)
        .output()
        .expect("curl");
    let v: Value = serde_json::from_slice(&form.stdout).unwrap();
    let raw: Value = serde_json::from_str(&srv.request("POST", "/locate", &jpeg).1).unwrap();
    assert_eq!((&v["lat"], &v["lon"]), (&raw["lat"], &raw["lon"]), "{v}");
    let empty_form = std::process::Command::new("curl")
        .args([
            "-s",
            "-o",
            "/dev/null",
            "-w",
            "%{http_code}",
            "-F",
            "note=hello",
        ])
        .arg(&url)
        .output()
        .unwrap();
    assert_eq!(String::from_utf8_lossy(&empty_form.stdout), "415");
    let h = srv.health();
    assert_eq!(h["frames"]["failed"], 1, "{h}");
    assert!(srv.child_alive());
}

impl Server {
    fn child_alive(&self) -> bool {
        // SAFETY: kill(pid, 0) only checks that the process exists.
        unsafe { libc::kill(self.child.id() as libc::pid_t, 0) == 0 }
    }
}

/// Opens `n` connections that send a request head one byte every 0.5 s (slowloris).
fn slow_clients(addr: &str, n: usize) -> Vec<TcpStream> {
    let socks: Vec<TcpStream> = (0..n).map(|_| TcpStream::connect(addr).unwrap()).collect();
    for s in &socks {
        s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        (&*s).write_all(b"P").unwrap();
    }
    let mut drip: Vec<TcpStream> = socks.iter().map(|s| s.try_clone().unwrap()).collect();
    std::thread::spawn(move || {
        for _ in 0..60 {
            std::thread::sleep(Duration::from_millis(500));
            // Once the server has cut a client off, its writes fail: that is the point.
            drip.retain_mut(|s| s.write_all(b"O").is_ok());
        }
    });
    socks
}

/// Each hostile case of the landed server answered without wedging it: slow clients in
/// every connection slot (status still answered, the clients cut off after the head's
/// deadline), more uploads than slots (every client gets an answer, none a reset), a
/// killed server's uploads removed by the next, and SIGTERM a normal stop.
#[test]
fn serve_cannot_be_wedged() {
    let env = Env::new();
    let db = util::brighton_gallery();
    // A folder left by a server that was killed (no process has this pid: pid_max <= 2^22).
    let stale = std::env::temp_dir().join("skyfix-serve-4194999");
    std::fs::create_dir_all(&stale).unwrap();
    std::fs::write(stale.join("upload-0.jpg"), b"x").unwrap();
    let mut srv = Server::start(&env, &db, &[]);
    assert!(!stale.exists(), "the dead server's uploads are removed");

    let t0 = Instant::now();
    let slow = slow_clients(&srv.addr, 16);
    std::thread::sleep(Duration::from_millis(300));
    // Every upload slot is held, and /health and /metrics are still answered.
    let h = srv.health();
    assert_eq!(h["status"], "ok", "{h}");
    assert_eq!(srv.request("GET", "/metrics", b"").0, 200);
    let upload = srv.request("POST", "/locate", &std::fs::read(photo(24)).unwrap());
    assert_eq!(upload.0, 503, "{}", upload.1);
    // The slow clients are cut off by the request deadline (10 s for a head), not later.
    for mut s in slow {
        let mut buf = Vec::new();
        let _ = s.read_to_end(&mut buf);
    }
    let held = t0.elapsed().as_secs_f64();
    assert!((9.0..16.0).contains(&held), "slow clients held {held:.1} s");

    // 20 uploads at once, more than the 16 slots: each gets a status, none a broken pipe.
    let jpeg = std::fs::read(photo(24)).unwrap();
    let statuses: Vec<u16> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..20)
            .map(|_| sc.spawn(|| srv.request("POST", "/locate", &jpeg).0))
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert!(
        statuses.iter().all(|s| [200, 503].contains(s)),
        "{statuses:?}"
    );
    assert!(statuses.contains(&200), "{statuses:?}");

    // SIGTERM: the frame in hand is finished, then a normal exit (0, no error line).
    // SAFETY: sends a signal to the child process this test started.
    unsafe { libc::kill(srv.child.id() as libc::pid_t, libc::SIGTERM) };
    let status = (0..100)
        .find_map(|_| {
            std::thread::sleep(Duration::from_millis(100));
            srv.child.try_wait().unwrap()
        })
        .expect("serve stops within 10 s of SIGTERM");
    let err = srv.err.lock().unwrap().clone();
    assert_eq!(status.code(), Some(0), "{err}");
    assert!(!err.contains("error:") && err.contains("stopped"), "{err}");
}

#[test]
fn serve_watches_a_folder_only_complete_photos_newest_first() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let dir = env.path("camera");
    std::fs::create_dir(&dir).unwrap();
    std::fs::copy(photo(18), dir.join("old.jpg")).unwrap();
    let srv = Server::start(&env, &db, &["--watch", dir.to_str().unwrap()]);
    assert_eq!(srv.health()["frames"]["watch_skipped"], 1);
    // A photo being written: a stable size is not enough without its end marker.
    let a = std::fs::read(photo(23)).unwrap();
    let mut file = std::fs::File::create(dir.join("a.jpg")).unwrap();
    file.write_all(&a[..a.len() * 3 / 5]).unwrap();
    file.flush().unwrap();
    std::thread::sleep(Duration::from_millis(600));
    assert_eq!(
        srv.health()["frames"]["in"],
        0,
        "a half-written photo was picked up"
    );
    file.write_all(&a[a.len() * 3 / 5..]).unwrap();
    drop(file);
    let t0 = Instant::now();
    while srv.health()["frames"]["in"] != 1 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the finished photo was not picked up"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    // While it is located, three photos arrive (renamed in, oldest first): only the newest
    // is located next, the two stale ones are dropped.
    let now = std::time::SystemTime::now();
    for (i, (name, n)) in [("b.jpg", 24), ("c.jpg", 25), ("d.jpg", 26)]
        .into_iter()
        .enumerate()
    {
        let tmp = dir.join(format!(".{name}.part"));
        std::fs::copy(photo(n), &tmp).unwrap();
        let f = std::fs::File::options().write(true).open(&tmp).unwrap();
        f.set_modified(now + Duration::from_secs(i as u64)).unwrap();
        drop(f);
        std::fs::rename(&tmp, dir.join(name)).unwrap();
    }
    let t0 = Instant::now();
    while srv.lines().len() < 2 {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "{}",
            srv.err.lock().unwrap()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(300));
    let names: Vec<String> = srv
        .lines()
        .iter()
        .map(|l| {
            l["image"]
                .as_str()
                .unwrap()
                .rsplit('/')
                .next()
                .unwrap()
                .to_string()
        })
        .collect();
    assert_eq!(names, ["a.jpg", "d.jpg"]);
    let h = srv.health();
    assert_eq!(
        (
            &h["frames"]["in"],
            &h["frames"]["out"],
            &h["frames"]["dropped"]
        ),
        (&Value::from(4), &Value::from(2), &Value::from(2)),
        "{h}"
    );
}

#[test]
fn geotag_writes_csv_geo_txt_and_exif_copies_that_agree() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let photos: Vec<PathBuf> = [23, 24, 25].into_iter().map(photo).collect();
    let before: Vec<_> = photos.iter().map(|p| util::fingerprint(p)).collect();
    let list = flight_csv(&env, &photos);
    let args = [
        "geotag",
        "--db",
        db.to_str().unwrap(),
        "--flight",
        list.to_str().unwrap(),
        "--no-gps-prior",
        "--csv",
        "pos.csv",
        "--odm-geo",
        "geo.txt",
        "--write-exif",
        "copies",
    ];
    env.ok(&args);
    let csv = std::fs::read_to_string(env.path("pos.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some(skyfix::geotag::CSV_HEADER));
    let rows: Vec<Vec<String>> = lines
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect();
    assert_eq!(rows.len(), 3);
    let geo = std::fs::read_to_string(env.path("geo.txt")).unwrap();
    let geo: Vec<&str> = geo.lines().collect();
    assert_eq!(geo[0], "EPSG:4326");
    for (i, r) in rows.iter().enumerate() {
        let (lat, lon): (f64, f64) = (r[1].parse().unwrap(), r[2].parse().unwrap());
        assert!(r[6].starts_with("skyfix "), "{r:?}");
        // geo.txt: image lon lat alt yaw pitch roll horizontal vertical accuracy.
        let g: Vec<&str> = geo[i + 1].split(' ').collect();
        assert_eq!(g[0], r[0]);
        assert!((g[1].parse::<f64>().unwrap() - lon).abs() < 1e-8);
        assert!((g[2].parse::<f64>().unwrap() - lat).abs() < 1e-8);
        assert_eq!(g.len(), 9, "{g:?}");
        assert!((g[7].parse::<f64>().unwrap() - r[4].parse::<f64>().unwrap()).abs() < 0.01);
        // The copy's EXIF, as GDAL reads it, is the CSV's position.
        let copy = env.path("copies").join(&r[0]);
        let (elat, elon) = util::gdal_gps(&copy);
        assert!(
            (elat - lat).abs() < 1e-7 && (elon - lon).abs() < 1e-7,
            "{copy:?}: {elat},{elon} vs {lat},{lon}"
        );
        // The source of the position, as GDAL reads GPSProcessingMethod: the 8-byte
        // character code `ASCII\0\0\0`, then the text (printed as hex bytes).
        let info = std::process::Command::new("gdalinfo")
            .arg(&copy)
            .output()
            .unwrap();
        let info = String::from_utf8_lossy(&info.stdout);
        let method: Vec<u8> = info
            .lines()
            .find_map(|l| l.trim().strip_prefix("EXIF_GPSProcessingMethod="))
            .unwrap_or_else(|| panic!("no GPSProcessingMethod in {info}"))
            .split(' ')
            .map(|b| u8::from_str_radix(b.trim_start_matches("0x"), 16).unwrap())
            .collect();
        assert_eq!(&method[..8], b"ASCII\0\0\0");
        assert_eq!(String::from_utf8_lossy(&method[8..]), r[6]);
        // The photo is the same photo; the GNSS truth is near.
        let orig = image::open(&photos[i]).unwrap().to_rgb8();
        assert_eq!(image::open(&copy).unwrap().to_rgb8(), orig);
        let (tlat, tlon) = util::gdal_gps(&photos[i]);
        let e = skyfix::geo::distance_m(tlat, tlon, lat, lon);
        assert!(e < 20.0, "{}: {e:.1} m from its GNSS position", r[0]);
    }
    let after: Vec<_> = photos.iter().map(|p| util::fingerprint(p)).collect();
    assert_eq!(before, after, "the originals are untouched");
    // Existing outputs need --force; the originals' own folder is refused.
    let out = env.fails(&args);
    assert_eq!(out.status.code(), Some(1));
    let drone = photos[0].parent().unwrap().to_str().unwrap().to_string();
    let mut into_originals = args.to_vec();
    into_originals[11] = &drone;
    into_originals.push("--force");
    let out = env.fails(&into_originals);
    assert!(String::from_utf8_lossy(&out.stderr).contains("originals"));
    in_place_keeps_mode_and_times(&env, &db, &photos[0]);
}

/// `geotag --in-place` on a read-only photo with an old time: tagged, mode and times kept.
fn in_place_keeps_mode_and_times(env: &Env, db: &Path, photo: &Path) {
    use std::os::unix::fs::PermissionsExt;
    let p = env.path("ro.jpg");
    std::fs::copy(photo, &p).unwrap();
    let old = std::time::SystemTime::UNIX_EPOCH + Duration::from_secs(1_500_000_000);
    let f = std::fs::File::options().write(true).open(&p).unwrap();
    f.set_times(
        std::fs::FileTimes::new()
            .set_modified(old)
            .set_accessed(old),
    )
    .unwrap();
    drop(f);
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o444)).unwrap();
    let list = env.path("ro.csv");
    std::fs::write(&list, "ro.jpg\n").unwrap();
    let (db, list) = (db.to_str().unwrap(), list.to_str().unwrap());
    env.ok(&[
        "geotag",
        "--db",
        db,
        "--flight",
        list,
        "--in-place",
        "--no-gps-prior",
    ]);
    let m = std::fs::metadata(&p).unwrap();
    assert_eq!(m.permissions().mode() & 0o777, 0o444);
    assert_eq!(m.modified().unwrap(), old);
    assert_ne!(
        util::fingerprint(&p),
        util::fingerprint(photo),
        "not tagged"
    );
    let (lat, lon) = util::gdal_gps(&p);
    let (tlat, tlon) = util::gdal_gps(photo);
    let d = skyfix::geo::distance_m(lat, lon, tlat, tlon);
    assert!(
        d > 0.0 && d < 20.0,
        "the tag is not skyfix's fix: {d} m from the GNSS"
    );
}
