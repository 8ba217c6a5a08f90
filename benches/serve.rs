//! Serve benchmark: frames/s and per-frame latency (p50/p95) of one `skyfix serve` (model
//! and gallery loaded once, the photos POSTed to `/locate` one after another) against one
//! `skyfix locate` process per photo, on the Brighton gallery and its 11 photos over the
//! orthophoto (DJI_0019-29), default flags (refinement on).
//!
//!     cargo bench --bench serve                          # 3 rounds of the 11 photos
//!     SKYFIX_BENCH_ROUNDS=1 cargo bench --bench serve
//!
//! Then a server streaming to a MAVLink receiver (`--mavlink udpout:`, `--no-track`, the
//! default 5 Hz) with the frames posted once a second, as a camera takes them: the latency
//! from a frame's upload to the first `GPS_INPUT` that carries its fix (p50/p95), and the
//! stream's mean and largest interval while frames are located.
//!
//! A locate's latency is its whole process (start, model and gallery load, the photo); a
//! serve frame's is its HTTP round trip (the upload, the fix, the answer); the server's
//! start-up is reported apart. The gallery is the tests' shared Brighton gallery (built
//! once per skyfix binary, under the target's tmp folder). Not a test: it asserts nothing about time; it prints a report.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Instant;

// The tests' harness: the same shared Brighton gallery and data paths.
#[path = "../tests/util.rs"]
mod util;

const SKYFIX: &str = env!("CARGO_BIN_EXE_skyfix");

/// Nearest-rank percentile `q` (0..1) of `v`, milliseconds.
fn percentile_ms(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let rank = ((q * s.len() as f64).ceil() as usize).clamp(1, s.len());
    s[rank - 1] * 1000.0
}

/// The report of `what`: throughput and latency over all frames, then over the first
/// round alone (`first` frames, each photo once: later rounds repeat the photos, which
/// the refinement's window cache serves faster than a flight's new photos).
fn report(what: &str, latencies: &[f64], total_s: f64, first: usize) -> f64 {
    let fps = latencies.len() as f64 / total_s;
    let one = &latencies[..first.min(latencies.len())];
    println!(
        "{what}: {} frames in {total_s:.1} s = {fps:.2} frames/s; latency p50 {:.0} ms, p95 {:.0} ms",
        latencies.len(),
        percentile_ms(latencies, 0.5),
        percentile_ms(latencies, 0.95)
    );
    println!(
        "  first round ({} photos once): {:.2} frames/s; latency p50 {:.0} ms, p95 {:.0} ms",
        one.len(),
        one.len() as f64 / one.iter().sum::<f64>(),
        percentile_ms(one, 0.5),
        percentile_ms(one, 0.95)
    );
    fps
}

/// A `skyfix serve` on a free port: the child and its address.
fn start_serve(db: &Path, extra: &[&str]) -> (Child, String, f64) {
    let t0 = Instant::now();
    let mut child = Command::new(SKYFIX)
        .arg("serve")
        .arg("--db")
        .arg(db)
        .args(["--http", "127.0.0.1:0"])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    let addr = loop {
        line.clear();
        assert!(err.read_line(&mut line).unwrap() > 0, "serve ended");
        if let Some(a) = line.trim().split("listening on http://").nth(1) {
            break a.to_string();
        }
    };
    // Keep draining stderr so the server never blocks on it.
    std::thread::spawn(move || std::io::copy(&mut err, &mut std::io::sink()));
    (child, addr, t0.elapsed().as_secs_f64())
}

/// POSTs `photo` to `/locate`: (seconds, the fix's lat/lon).
fn post(addr: &str, photo: &Path) -> (f64, (f64, f64)) {
    let bytes = std::fs::read(photo).unwrap();
    let t0 = Instant::now();
    let mut s = TcpStream::connect(addr).unwrap();
    let head = format!(
        "POST /locate HTTP/1.1\r\nHost: bench\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        bytes.len()
    );
    s.write_all(head.as_bytes()).unwrap();
    s.write_all(&bytes).unwrap();
    let mut resp = Vec::new();
    s.read_to_end(&mut resp).unwrap();
    let secs = t0.elapsed().as_secs_f64();
    let text = String::from_utf8_lossy(&resp);
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    let body = text.split_once("\r\n\r\n").unwrap().1;
    (secs, latlon(body))
}

fn latlon(json: &str) -> (f64, f64) {
    let v: serde_json::Value = serde_json::from_str(json.trim()).unwrap();
    (v["lat"].as_f64().unwrap(), v["lon"].as_f64().unwrap())
}

fn main() {
    let rounds: usize = std::env::var("SKYFIX_BENCH_ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let t0 = Instant::now();
    let db = util::brighton_gallery();
    println!(
        "gallery: {} ({:.1} s to build or find)",
        db.display(),
        t0.elapsed().as_secs_f64()
    );
    let photos: Vec<PathBuf> = (19..=29)
        .map(|i| util::data(&format!("brighton_beach/drone/DJI_00{i}.JPG")))
        .collect();
    let frames: Vec<&PathBuf> = (0..rounds).flat_map(|_| &photos).collect();
    println!(
        "{} frames: {} photos x {rounds} rounds, {} cores",
        frames.len(),
        photos.len(),
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );

    // One process per photo.
    let mut lat_locate = Vec::new();
    let mut fixes_locate = Vec::new();
    let t0 = Instant::now();
    for p in &frames {
        let t = Instant::now();
        let out = Command::new(SKYFIX)
            .arg("locate")
            .arg("--db")
            .arg(&db)
            .arg("--json")
            .arg(p)
            .output()
            .unwrap();
        lat_locate.push(t.elapsed().as_secs_f64());
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        fixes_locate.push(latlon(&String::from_utf8_lossy(&out.stdout)));
    }
    let fps_locate = report(
        "locate, one process per photo",
        &lat_locate,
        t0.elapsed().as_secs_f64(),
        photos.len(),
    );

    // One server: each frame on its own (as locate), then keeping the track.
    for (what, extra) in [
        ("serve --no-track", &["--no-track"][..]),
        ("serve (tracking)", &[][..]),
    ] {
        let (mut child, addr, startup) = start_serve(&db, extra);
        let mut lat = Vec::new();
        let mut same = 0;
        let t0 = Instant::now();
        for (p, want) in frames.iter().zip(&fixes_locate) {
            let (secs, fix) = post(&addr, p);
            lat.push(secs);
            same += usize::from(fix == *want);
        }
        let fps = report(what, &lat, t0.elapsed().as_secs_f64(), photos.len());
        println!(
            "  start-up to listening {startup:.2} s (excluded); fixes equal to locate's: {same} of {}; {:.1}x locate's frames/s",
            frames.len(),
            fps / fps_locate
        );
        let _ = child.kill();
        let _ = child.wait();
    }
    stream_latency(&db, &frames);
}

/// A server streaming `GPS_INPUT` to a UDP socket here while `frames` are posted once a
/// second: arrival to the first message carrying each frame's fix (within that second),
/// and the intervals.
fn stream_latency(db: &Path, frames: &[&PathBuf]) {
    use mavlink::dialects::common::MavMessage;
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let url = format!("udpout:{}", sock.local_addr().unwrap());
    let (mut child, addr, _) = start_serve(db, &["--no-track", "--mavlink", &url]);
    let got = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let g = got.clone();
    std::thread::spawn(move || {
        let mut buf = [0u8; 512];
        while let Ok(n) = sock.recv(&mut buf) {
            let msg = mavlink::MavlinkReader::new(&buf[..n])
                .read_message::<MavMessage>(mavlink::MavlinkVersion::V2);
            if let Ok((_, MavMessage::GPS_INPUT(d))) = msg {
                g.lock().unwrap().push((Instant::now(), d.lat, d.lon));
            }
        }
    });
    let t_start = Instant::now();
    let mut sent = Vec::new();
    for (i, p) in frames.iter().enumerate() {
        let due = t_start + std::time::Duration::from_secs(i as u64);
        std::thread::sleep(due.saturating_duration_since(Instant::now()));
        let t = Instant::now();
        let (_, (lat, lon)) = post(&addr, p);
        sent.push((t, (lat * 1e7).round() as i32, (lon * 1e7).round() as i32));
    }
    std::thread::sleep(std::time::Duration::from_millis(500));
    let msgs = got.lock().unwrap().clone();
    let latency: Vec<f64> = sent
        .iter()
        .filter_map(|(t, lat, lon)| {
            msgs.iter()
                .find(|(at, la, lo)| {
                    at >= t && (*at - *t).as_secs_f64() < 1.0 && la == lat && lo == lon
                })
                .map(|(at, _, _)| (*at - *t).as_secs_f64())
        })
        .collect();
    let during: Vec<f64> = msgs
        .windows(2)
        .filter(|w| w[0].0 >= t_start)
        .map(|w| (w[1].0 - w[0].0).as_secs_f64())
        .collect();
    let mean = during.iter().sum::<f64>() / during.len().max(1) as f64;
    let max = during.iter().copied().fold(0.0, f64::max);
    println!(
        "serve --mavlink (5 Hz stream, --no-track, a frame a second): upload to the first GPS_INPUT with its fix p50 {:.0} ms, p95 {:.0} ms ({} of {} frames seen); stream interval mean {:.0} ms, max {:.0} ms over {} messages",
        percentile_ms(&latency, 0.5),
        percentile_ms(&latency, 0.95),
        latency.len(),
        sent.len(),
        mean * 1000.0,
        max * 1000.0,
        during.len() + 1
    );
    let _ = child.kill();
    let _ = child.wait();
}
