//! `skyfix serve` feeding a real MAVLink flight controller: `tests/fc.py` on pymavlink
//! (installed by `scripts/setup.sh` in `.cache/mavlink-venv`) receives the position stream
//! and sends telemetry back, over UDP and TCP.
//!
//! The replayed flight is the straight leg of the Brighton photos (DJI_0024..29, 15 m
//! apart) posted once a second: 15 m/s in replay time. Its truth is the photos' EXIF GPS,
//! interpolated in that time.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde_json::Value;

use crate::serve::{photo, Server};
use crate::util::{self, Env};

/// The flight controller: pymavlink listening on `URL`, its received messages collected.
struct Fc {
    child: Child,
    stdin: ChildStdin,
    port: u16,
    got: Arc<Mutex<Vec<Value>>>,
}

impl Fc {
    fn start(scheme: &str) -> Fc {
        let py = Path::new(env!("CARGO_MANIFEST_DIR")).join(".cache/mavlink-venv/bin/python");
        assert!(
            py.exists(),
            "{} missing: run scripts/setup.sh",
            py.display()
        );
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fc.py");
        let mut child = Command::new(py)
            .arg(script)
            .arg(format!("{scheme}:127.0.0.1:0"))
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start tests/fc.py");
        let stdin = child.stdin.take().unwrap();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let first = lines.next().expect("fc.py says its port").unwrap();
        let port = first.strip_prefix("listening ").unwrap().parse().unwrap();
        let got = Arc::new(Mutex::new(Vec::new()));
        let g = got.clone();
        std::thread::spawn(move || {
            for l in lines.map_while(Result::ok) {
                g.lock().unwrap().push(serde_json::from_str(&l).unwrap());
            }
        });
        Fc {
            child,
            stdin,
            port,
            got,
        }
    }

    /// What the autopilot says from now on: `yaw_deg rel_alt_m vn ve` or `gnss LAT LON H_ACC`.
    fn say(&mut self, line: &str) {
        writeln!(self.stdin, "{line}").unwrap();
        self.stdin.flush().unwrap();
    }

    fn of(&self, kind: &str) -> Vec<Value> {
        let got = self.got.lock().unwrap();
        got.iter().filter(|m| m["type"] == kind).cloned().collect()
    }

    fn texts(&self) -> Vec<String> {
        self.of("STATUSTEXT")
            .iter()
            .map(|m| m["text"].as_str().unwrap().to_string())
            .collect()
    }
}

impl Drop for Fc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn unix_s(t: SystemTime) -> f64 {
    t.duration_since(UNIX_EPOCH).unwrap().as_secs_f64()
}

/// The leg's photos and their EXIF GPS positions.
fn leg() -> Vec<(PathBuf, (f64, f64))> {
    (24..=29)
        .map(|n| {
            let p = photo(n);
            let gps = skyfix::localize::photo::read_meta_file(&p)
                .unwrap()
                .gps
                .unwrap();
            (p, gps)
        })
        .collect()
}

/// The flight's position `t` seconds into the replay (photo i at i s; on along the last
/// stretch after the last).
fn truth(gps: &[(f64, f64)], t: f64) -> (f64, f64) {
    let t = t.max(0.0);
    let i = (t.floor() as usize).min(gps.len() - 2);
    let w = t - i as f64;
    let (a, b) = (gps[i], gps[i + 1]);
    (a.0 + w * (b.0 - a.0), a.1 + w * (b.1 - a.1))
}

/// Posts the leg's photos once a second from `t0` (each on a thread of its own, as a camera
/// would, whether or not the last one is located), with `time-s` the replay time.
fn replay(srv: &Server, photos: &[PathBuf]) -> (SystemTime, Vec<(u16, Value)>) {
    let t0 = SystemTime::now();
    let start = Instant::now();
    let answers: Vec<_> = std::thread::scope(|s| {
        let handles: Vec<_> = photos
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let at = start + Duration::from_secs(i as u64);
                std::thread::sleep(at.saturating_duration_since(Instant::now()));
                s.spawn(move || srv.locate(p, &format!("time-s={i}&name=DJI_{i}")))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    (t0, answers)
}

/// ArduPilot's GPS health (libraries/AP_GPS/AP_GPS.cpp): `update_instance` counts frames
/// more than `gps_max_delta_ms = 245` after the last (`delayed_count`, reset by a frame in
/// time) and keeps `average_delta_ms = 0.98 * avg + 0.02 * delta` (seeded with the first
/// delta); `is_healthy` needs `delayed_count < 2` and `average_delta_ms < 215`. Returns the
/// first message index at which it fails, if any.
fn ardupilot_unhealthy_at(times: &[f64]) -> Option<usize> {
    let (mut avg, mut delayed) = (None::<f64>, 0);
    for (i, w) in times.windows(2).enumerate() {
        let d = (w[1] - w[0]) * 1000.0;
        delayed = if d > 245.0 { delayed + 1 } else { 0 };
        let a = avg.map_or(d, |a| 0.98 * a + 0.02 * d);
        avg = Some(a);
        if delayed >= 2 || a >= 215.0 {
            return Some(i + 1);
        }
    }
    None
}

#[test]
fn serve_streams_a_healthy_gps_with_velocity_to_pymavlink() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let fc = Fc::start("udpin");
    let url = format!("udpout:127.0.0.1:{}", fc.port);
    let srv = Server::start(&env, &db, &["--mavlink", &url, "--max-fix-age-s", "2"]);
    let flight = leg();
    let photos: Vec<PathBuf> = flight.iter().map(|(p, _)| p.clone()).collect();
    let gps: Vec<(f64, f64)> = flight.iter().map(|(_, g)| *g).collect();
    let (t0, answers) = replay(&srv, &photos);
    std::thread::sleep(Duration::from_secs(4));
    let t0 = unix_s(t0);
    let stream = fc.of("GPS_INPUT");
    let times: Vec<f64> = stream.iter().map(|m| f(&m["t"])).collect();
    assert!(stream.len() >= 45, "{} GPS_INPUT in 9 s", stream.len());
    assert_eq!(
        ardupilot_unhealthy_at(&times),
        None,
        "receipt times {times:?}"
    );

    // Every message with a position lies on the flight within its stated accuracy (3
    // sigma), at the time it is for; and the velocity agrees with the flight's. After the
    // last frame (5 s) the flight is not known: a second more is taken as straight on.
    let v_true = {
        let (a, b) = (gps[0], gps[gps.len() - 1]);
        let n = (b.0 - a.0) * skyfix::geo::metres_per_deg_lat(a.0) / (gps.len() - 1) as f64;
        let e = (b.1 - a.1) * skyfix::geo::metres_per_deg_lon(a.0) / (gps.len() - 1) as f64;
        (n, e)
    };
    let mut checked = 0;
    for m in stream.iter().filter(|m| m["lat"] != 0) {
        let t = f(&m["time_usec"]) / 1e6 - t0;
        if t > 6.0 {
            continue;
        }
        let (lat, lon) = (f(&m["lat"]) / 1e7, f(&m["lon"]) / 1e7);
        let (tl, to) = truth(&gps, t);
        let d = skyfix::geo::distance_m(lat, lon, tl, to);
        let acc = f(&m["horiz_accuracy"]);
        assert!(
            d <= 3.0 * acc,
            "at {t:.2} s: {d:.1} m off, accuracy {acc:.1} m: {m}"
        );
        let sacc = f(&m["speed_accuracy"]);
        if sacc < 4.0 {
            let dv = (f(&m["vn"]) - v_true.0).hypot(f(&m["ve"]) - v_true.1);
            assert!(
                dv <= 3.0 * sacc + 1.0,
                "at {t:.2} s: velocity {dv:.1} m/s off ({sacc:.1}): {m}"
            );
        }
        checked += 1;
    }
    assert!(checked >= 20, "{checked} positions checked");

    // A 3D fix only after a trusted fix, never more than --max-fix-age-s (2 s) after the
    // last trusted one the track took; "no fix" (1) otherwise, the stream going on.
    let trusted: Vec<f64> = answers
        .iter()
        .enumerate()
        .filter(|(_, (st, a))| {
            *st == 200
                && a["refined"] == true
                && a["integrity"] == "ok"
                && a["track"]["rejected"] == false
        })
        .map(|(i, _)| i as f64)
        .collect();
    let fixes: Vec<f64> = stream
        .iter()
        .filter(|m| m["fix_type"] == 3)
        .map(|m| f(&m["time_usec"]) / 1e6 - t0)
        .collect();
    assert!(!trusted.is_empty() && !fixes.is_empty(), "{answers:?}");
    let last = trusted.last().unwrap();
    assert!(
        fixes.iter().all(|t| *t <= last + 2.0 + 0.6),
        "3D fixes at {fixes:?}, trusted {trusted:?}"
    );
    assert!(stream
        .iter()
        .all(|m| m["fix_type"] == 3 || m["fix_type"] == 1));
    assert_eq!(stream.last().unwrap()["fix_type"], 1);
    assert!(stream.iter().any(|m| f(&m["satellites_visible"]) == 0.0));
    // HEARTBEAT at 1 Hz and the start told.
    let beats = fc.of("HEARTBEAT").len();
    assert!((7..=12).contains(&beats), "{beats} heartbeats in ~10 s");
    assert!(
        fc.texts().iter().any(|t| t.starts_with("skyfix: up")),
        "{:?}",
        fc.texts()
    );
    let h = srv.health();
    assert!(f(&h["stream"]["sent"]) >= 45.0, "{h}");
}

/// JPEG bytes of `p` without its APP1 segments (EXIF and XMP): what a live camera writes.
fn stripped(p: &Path) -> Vec<u8> {
    let b = std::fs::read(p).unwrap();
    let mut out = b[..2].to_vec();
    let mut i = 2;
    while i + 4 <= b.len() && b[i] == 0xFF {
        let marker = b[i + 1];
        let len = usize::from(u16::from_be_bytes([b[i + 2], b[i + 3]]));
        if marker == 0xDA {
            break;
        }
        if marker != 0xE1 {
            out.extend_from_slice(&b[i..i + 2 + len]);
        }
        i += 2 + len;
    }
    out.extend_from_slice(&b[i..]);
    out
}

#[test]
fn frames_without_exif_take_the_autopilots_heading_and_height() {
    let env = Env::new();
    let db = util::brighton_gallery();
    // The same photos with their EXIF, alone (no track, no GPS prior), as the reference;
    // both servers told the gimbal's look (the XMP's pitch, -89.9), which a bare frame
    // lacks, so that the matches correct the same look in both.
    let common = [
        "--no-track",
        "--no-gps-prior",
        "--hfov-deg",
        "83.97",
        "--look-deg",
        "0.1,0",
    ];
    let srv = Server::start(&env, &db, &common);
    let flight = leg();
    let with_exif: Vec<Value> = flight.iter().map(|(p, _)| srv.locate(p, "").1).collect();
    drop(srv);

    // Over TCP this time: the flight controller listens, skyfix connects.
    let mut fc = Fc::start("tcpin");
    let url = format!("tcpout:127.0.0.1:{}", fc.port);
    let mut args = common.to_vec();
    args.extend(["--mavlink", &url]);
    let srv = Server::start(&env, &db, &args);
    let mut refined = (0, 0);
    for ((p, _), reference) in flight.iter().zip(&with_exif) {
        let meta = skyfix::localize::photo::read_meta_file(p).unwrap();
        let (yaw, alt) = (meta.yaw_deg.unwrap(), meta.relative_altitude_m.unwrap());
        fc.say(&format!("{yaw} {alt} - -"));
        std::thread::sleep(Duration::from_millis(400));
        let body = stripped(p);
        let bare = env.path("bare.jpg");
        std::fs::write(&bare, &body).unwrap();
        assert!(skyfix::localize::photo::read_meta_file(&bare)
            .unwrap()
            .yaw_deg
            .is_none());
        let (status, v) = srv.locate(&bare, "");
        assert_eq!(status, 200, "{v}");
        let turn = v["autopilot"]["heading_deg"]
            .as_f64()
            .map(|h| (h - yaw + 180.0).rem_euclid(360.0) - 180.0);
        assert!(turn.is_some_and(|d| d.abs() < 0.01), "yaw {yaw}: {v}");
        assert_eq!(v["autopilot"]["height_from"], "relative_alt", "{v}");
        let d = skyfix::geo::distance_m(
            f(&v["lat"]),
            f(&v["lon"]),
            f(&reference["lat"]),
            f(&reference["lon"]),
        );
        assert!(d < 1.0, "{}: {d:.2} m from the fix with EXIF", p.display());
        refined.0 += usize::from(reference["refined"] == true);
        refined.1 += usize::from(v["refined"] == true);
    }
    assert_eq!(refined.0, refined.1);
    assert!(refined.0 >= 2, "{refined:?}");

    // The autopilot's own GNSS, 300 m away: a spoofing warning, in /health and on the link.
    let (lat, lon) = skyfix::geo::destination(
        f(&with_exif[0]["lat"]),
        f(&with_exif[0]["lon"]),
        90.0,
        300.0,
    );
    fc.say(&format!("gnss {lat} {lon} 2.0"));
    std::thread::sleep(Duration::from_millis(400));
    srv.locate(&flight[0].0, "");
    let h = srv.health();
    assert_eq!(h["gnss"]["agree"], false, "{h}");
    assert!((f(&h["gnss"]["distance_m"]) - 300.0).abs() < 30.0, "{h}");
    let t0 = Instant::now();
    while !fc.texts().iter().any(|t| t.contains("GNSS")) && t0.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        fc.texts()
            .iter()
            .any(|t| t.starts_with("skyfix: GNSS") && t.ends_with("m off visual fix")),
        "{:?}",
        fc.texts()
    );
    let (_, metrics) = srv.request("GET", "/metrics", b"");
    let distance = metrics
        .lines()
        .find_map(|l| l.strip_prefix("skyfix_gnss_distance_metres "))
        .map(|v| v.parse::<f64>().unwrap());
    assert!(
        distance.is_some_and(|d| (d - 300.0).abs() < 30.0),
        "{metrics}"
    );
}

/// A camera fixed under the airframe (`--camera-mount fixed`): frames shot tilted by
/// `cut-queries`' camera from 40 m over the Brighton orthophoto, posted while the flight
/// controller's ATTITUDE holds each shot's pitch and roll (roll = minus the shot's lean to
/// the right), are fixed at the camera's nadir, not at their centres' ground 2-10 m away.
#[test]
fn a_fixed_camera_is_fixed_at_its_nadir_from_the_autopilots_attitude() {
    let env = Env::new();
    let db = util::brighton_gallery();
    env.ok(&[
        "cut-queries",
        "--mosaic",
        &util::brighton_ortho(),
        "--db",
        db.to_str().unwrap(),
        "--n",
        "4",
        "--heading",
        "random",
        "--seed",
        "5",
        "--tilt-deg",
        "10",
        "--altitude-m",
        "40",
        "--hfov-deg",
        "70",
        "--fill-rgb",
        "255,255,255",
        "-o",
        "shots",
        "--quiet",
    ]);
    let camera = std::fs::read_to_string(env.path("shots/camera.csv")).unwrap();
    let mut fc = Fc::start("udpin");
    let url = format!("udpout:127.0.0.1:{}", fc.port);
    let args = [
        "--no-track",
        "--hfov-deg",
        "70",
        "--camera-mount",
        "fixed",
        "--mavlink",
        &url,
    ];
    let srv = Server::start(&env, &db, &args);
    for line in camera.lines().skip(1) {
        let c: Vec<&str> = line.split(',').collect();
        let n = |i: usize| c[i].parse::<f64>().unwrap();
        let (nadir, heading, pitch, roll) = ((n(1), n(2)), n(3), n(4), n(5));
        fc.say(&format!("{heading} 40 - -"));
        fc.say(&format!("att {pitch} {}", -roll));
        std::thread::sleep(Duration::from_millis(400));
        let (status, v) = srv.locate(&env.path(&format!("shots/{}", c[0])), "");
        assert_eq!(status, 200, "{v}");
        assert!(
            (f(&v["autopilot"]["pitch_deg"]) - pitch).abs() < 0.01,
            "{v}"
        );
        assert!((f(&v["autopilot"]["roll_deg"]) + roll).abs() < 0.01, "{v}");
        assert_eq!(v["refined"], true, "{v}");
        let d = skyfix::geo::distance_m(f(&v["lat"]), f(&v["lon"]), nadir.0, nadir.1);
        let lean = 40.0 * (pitch.to_radians().tan().hypot(roll.to_radians().tan()));
        eprintln!(
            "{}: {d:.2} m from the nadir (the centre lies {lean:.1} m from it)",
            c[0]
        );
        assert!(
            lean > 2.0 && d < 1.0,
            "{}: {d:.2} m from the nadir: {v}",
            c[0]
        );
    }
}

#[test]
fn px4_gets_odometry_with_velocity_and_global_position_at_the_rate() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let fc = Fc::start("udpin");
    let url = format!("udpout:127.0.0.1:{}", fc.port);
    let srv = Server::start(
        &env,
        &db,
        &[
            "--mavlink",
            &url,
            "--autopilot",
            "px4-odometry",
            "--rate-hz",
            "10",
        ],
    );
    let photos: Vec<PathBuf> = leg().into_iter().take(3).map(|(p, _)| p).collect();
    replay(&srv, &photos);
    std::thread::sleep(Duration::from_secs(1));
    let origins = fc.of("SET_GPS_GLOBAL_ORIGIN");
    assert_eq!(origins.len(), 1);
    let odo = fc.of("ODOMETRY");
    assert!(odo.len() >= 25, "{} ODOMETRY in 3 s at 10 Hz", odo.len());
    // Once two fixes gave the velocity: north/east in the local frame, with its variance.
    let moving: Vec<&Value> = odo.iter().filter(|m| m["vx"].is_number()).collect();
    assert!(!moving.is_empty(), "{odo:?}");
    for m in &moving {
        assert_eq!(m["child_frame_id"], 1, "MAV_FRAME_LOCAL_NED: {m}");
        assert!(f(&m["velocity_covariance"][0]) > 0.0);
        assert_eq!(m["vz"], 0.0);
    }
    drop(srv);
    let srv = Server::start(&env, &db, &["--mavlink", &url, "--autopilot", "px4"]);
    srv.locate(&photos[0], "");
    std::thread::sleep(Duration::from_secs(2));
    let g = fc.of("GLOBAL_POSITION_SENSOR");
    assert!(
        g.len() >= 8,
        "{} GLOBAL_POSITION_SENSOR in 2 s at 5 Hz",
        g.len()
    );
    assert!(g.iter().all(|m| m["eph"].as_f64().is_some_and(|e| e > 0.0)));
}
