//! What the server counts: frames in, located, failed and dropped, fixes by kind, the
//! latency of each stage of a frame as a histogram, and the last fix. `GET /health` shows
//! them as JSON, `GET /metrics` in the Prometheus text format (version 0.0.4).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::Instant;

use serde_json::json;

/// Upper bounds of the latency buckets, seconds.
pub const BUCKETS_S: [f64; 12] = [
    0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
];

/// The stages a frame goes through, in order: waiting in the queue; the fix's own stages
/// (`stages_ms` of the fix: reading the file, EXIF/XMP, decoding, the GDAL warps, the
/// embedding, the scan, fusion, re-ranking, refinement); output (JSON and MAVLink); and all
/// of it from arrival to answer.
pub const STAGES: [&str; 12] = [
    "queue", "read", "exif", "decode", "warp", "embed", "scan", "fuse", "rerank", "refine",
    "output", "total",
];

/// A cumulative histogram of durations.
#[derive(Debug, Clone, Default)]
pub struct Histogram {
    counts: [u64; BUCKETS_S.len()],
    sum_s: f64,
    count: u64,
}

impl Histogram {
    pub fn observe(&mut self, s: f64) {
        for (c, le) in self.counts.iter_mut().zip(BUCKETS_S) {
            if s <= le {
                *c += 1;
            }
        }
        self.sum_s += s;
        self.count += 1;
    }
}

/// How one located frame went, for the counters.
#[derive(Debug, Clone, Copy)]
pub struct Observed {
    pub refined: bool,
    pub rejected: bool,
    pub lost: bool,
    pub lat: f64,
    pub lon: f64,
    pub error_m: f64,
}

/// The server's counters.
#[derive(Debug)]
pub struct Stats {
    pub started: Instant,
    /// Frames accepted into the queue (uploads and watched files).
    pub frames_in: u64,
    /// Frames located.
    pub frames_out: u64,
    /// Frames that could not be located (bad photo, no match).
    pub frames_failed: u64,
    /// Frames replaced in the queue by a newer one before they were processed.
    pub frames_dropped: u64,
    /// Photos already in the watched folder when the server started (never processed).
    pub watch_skipped: u64,
    pub fixes: BTreeMap<&'static str, u64>,
    pub stages: BTreeMap<&'static str, Histogram>,
    pub http: BTreeMap<u16, u64>,
    pub last_fix: Option<(Instant, Observed)>,
    /// Failures sending to the flight controller.
    pub mavlink_errors: u64,
    /// When the frame being located was taken up (None while the worker waits).
    pub busy_since: Option<Instant>,
    /// The position stream: messages sent, of them 3D fixes, and the last one.
    pub streamed: u64,
    pub streamed_fixes: u64,
    pub last_streamed: Option<Streamed>,
    /// The latest comparison with the autopilot's own GNSS.
    pub gnss: Option<GnssCheck>,
}

/// The last message of the position stream.
#[derive(Debug, Clone, Copy)]
pub struct Streamed {
    pub fix: bool,
    pub accuracy_m: f64,
    pub fix_age_s: Option<f64>,
}

/// The distance between the visual position and the autopilot's GNSS.
#[derive(Debug, Clone, Copy)]
pub struct GnssCheck {
    pub distance_m: f64,
    /// 1-sigma of the difference (both accuracies together), metres.
    pub sigma_m: f64,
    pub agree: bool,
}

/// A frame located for longer than this makes the worker "stuck" in `/health` (503).
pub const STUCK_S: f64 = 30.0;

impl Default for Stats {
    fn default() -> Self {
        Stats {
            started: Instant::now(),
            frames_in: 0,
            frames_out: 0,
            frames_failed: 0,
            frames_dropped: 0,
            watch_skipped: 0,
            fixes: ["refined", "retrieval", "rejected", "lost"]
                .into_iter()
                .map(|k| (k, 0))
                .collect(),
            stages: STAGES.iter().map(|s| (*s, Histogram::default())).collect(),
            http: BTreeMap::new(),
            last_fix: None,
            mavlink_errors: 0,
            busy_since: None,
            streamed: 0,
            streamed_fixes: 0,
            last_streamed: None,
            gnss: None,
        }
    }
}

impl Stats {
    /// Counts a located frame.
    pub fn located(&mut self, o: Observed) {
        self.frames_out += 1;
        let kind = if o.refined { "refined" } else { "retrieval" };
        *self.fixes.entry(kind).or_default() += 1;
        if o.rejected {
            *self.fixes.entry("rejected").or_default() += 1;
        }
        if o.lost {
            *self.fixes.entry("lost").or_default() += 1;
        }
        self.last_fix = Some((Instant::now(), o));
    }

    /// Counts a message of the position stream (`None`: no estimate to send).
    pub fn streamed(&mut self, s: Option<&super::stream::Sample>) {
        self.streamed += 1;
        self.streamed_fixes += u64::from(s.is_some_and(|s| s.fix));
        self.last_streamed = s.map(|s| Streamed {
            fix: s.fix,
            accuracy_m: s.accuracy_m,
            fix_age_s: s.fix_age_s,
        });
    }

    /// Seconds the worker has been on its current frame, when longer than [`STUCK_S`].
    pub fn stuck_s(&self) -> Option<f64> {
        self.busy_since
            .map(|t| t.elapsed().as_secs_f64())
            .filter(|s| *s > STUCK_S)
    }

    pub fn observe(&mut self, stage: &'static str, seconds: f64) {
        self.stages.entry(stage).or_default().observe(seconds);
    }

    /// Seconds since the last fix.
    pub fn last_fix_age_s(&self) -> Option<f64> {
        self.last_fix.map(|(t, _)| t.elapsed().as_secs_f64())
    }

    /// The counters as the `/health` object; `about` describes the gallery and model.
    pub fn health(&self, about: &serde_json::Value) -> serde_json::Value {
        let last = self.last_fix.map(|(t, o)| {
            json!({"age_s": t.elapsed().as_secs_f64(), "lat": o.lat, "lon": o.lon,
                   "error_m": o.error_m, "refined": o.refined, "rejected": o.rejected})
        });
        let stream = self.last_streamed.map(|s| {
            json!({"sent": self.streamed, "fixes": self.streamed_fixes, "fix": s.fix,
                   "accuracy_m": s.accuracy_m, "fix_age_s": s.fix_age_s})
        });
        let gnss = self
            .gnss
            .map(|g| json!({"distance_m": g.distance_m, "sigma_m": g.sigma_m, "agree": g.agree}));
        json!({
            "status": if self.stuck_s().is_some() { "stuck" } else { "ok" },
            "busy_s": self.busy_since.map(|t| t.elapsed().as_secs_f64()),
            "stream": stream,
            "gnss": gnss,
            "uptime_s": self.started.elapsed().as_secs_f64(),
            "version": about["version"],
            "gallery": about["gallery"],
            "model": about["model"],
            "frames": {"in": self.frames_in, "out": self.frames_out,
                       "failed": self.frames_failed, "dropped": self.frames_dropped,
                       "watch_skipped": self.watch_skipped},
            "fixes": self.fixes,
            "last_fix_age_s": self.last_fix_age_s(),
            "last_fix": last,
            "mavlink_errors": self.mavlink_errors,
        })
    }

    /// The counters in the Prometheus text format. (Long: a flat list, one metric family
    /// after another.)
    pub fn prometheus(&self) -> String {
        let mut out = String::new();
        family(&mut out, "skyfix_frames_total", "counter",
            "Frames by outcome: in (queued), out (located), failed, dropped (replaced by a newer frame).");
        for (k, v) in [
            ("in", self.frames_in),
            ("out", self.frames_out),
            ("failed", self.frames_failed),
            ("dropped", self.frames_dropped),
        ] {
            let _ = writeln!(out, "skyfix_frames_total{{outcome=\"{k}\"}} {v}");
        }
        family(
            &mut out,
            "skyfix_fixes_total",
            "counter",
            "Fixes by kind: refined (geometric fit) or retrieval; rejected and lost by the track.",
        );
        for (k, v) in &self.fixes {
            let _ = writeln!(out, "skyfix_fixes_total{{kind=\"{k}\"}} {v}");
        }
        family(
            &mut out,
            "skyfix_stage_seconds",
            "histogram",
            "Latency of each stage of a frame.",
        );
        for (stage, h) in &self.stages {
            h.write(
                &mut out,
                "skyfix_stage_seconds",
                &format!("stage=\"{stage}\""),
            );
        }
        family(
            &mut out,
            "skyfix_http_responses_total",
            "counter",
            "HTTP responses by status code.",
        );
        for (code, n) in &self.http {
            let _ = writeln!(out, "skyfix_http_responses_total{{code=\"{code}\"}} {n}");
        }
        family(
            &mut out,
            "skyfix_mavlink_errors_total",
            "counter",
            "Messages that could not be sent to the flight controller.",
        );
        let _ = writeln!(out, "skyfix_mavlink_errors_total {}", self.mavlink_errors);
        family(
            &mut out,
            "skyfix_stream_messages_total",
            "counter",
            "Messages of the position stream: all, and those sent as a 3D fix.",
        );
        let _ = writeln!(
            out,
            "skyfix_stream_messages_total{{kind=\"all\"}} {}",
            self.streamed
        );
        let _ = writeln!(
            out,
            "skyfix_stream_messages_total{{kind=\"fix\"}} {}",
            self.streamed_fixes
        );
        if let Some(g) = self.gnss {
            family(
                &mut out,
                "skyfix_gnss_distance_metres",
                "gauge",
                "Distance between the visual position and the autopilot's GNSS.",
            );
            let _ = writeln!(out, "skyfix_gnss_distance_metres {}", g.distance_m);
        }
        if let Some(age) = self.last_fix_age_s() {
            family(
                &mut out,
                "skyfix_last_fix_age_seconds",
                "gauge",
                "Seconds since the last fix.",
            );
            let _ = writeln!(out, "skyfix_last_fix_age_seconds {age}");
        }
        out
    }
}

/// The `# HELP` and `# TYPE` lines of a metric family.
fn family(out: &mut String, name: &str, kind: &str, help: &str) {
    let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
}

impl Histogram {
    /// The `_bucket`, `_sum` and `_count` lines of this histogram under `labels`.
    fn write(&self, out: &mut String, name: &str, labels: &str) {
        for (c, le) in self.counts.iter().zip(BUCKETS_S) {
            let _ = writeln!(out, "{name}_bucket{{{labels},le=\"{le}\"}} {c}");
        }
        let _ = writeln!(out, "{name}_bucket{{{labels},le=\"+Inf\"}} {}", self.count);
        let _ = writeln!(out, "{name}_sum{{{labels}}} {}", self.sum_s);
        let _ = writeln!(out, "{name}_count{{{labels}}} {}", self.count);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histograms_are_cumulative_and_exported() {
        let mut st = Stats::default();
        st.observe("retrieval", 0.07);
        st.observe("retrieval", 0.3);
        st.located(Observed {
            refined: true,
            rejected: false,
            lost: false,
            lat: 1.0,
            lon: 2.0,
            error_m: 1.5,
        });
        let text = st.prometheus();
        assert!(text.contains("skyfix_stage_seconds_bucket{stage=\"retrieval\",le=\"0.05\"} 0"));
        assert!(text.contains("skyfix_stage_seconds_bucket{stage=\"retrieval\",le=\"0.1\"} 1"));
        assert!(text.contains("skyfix_stage_seconds_bucket{stage=\"retrieval\",le=\"+Inf\"} 2"));
        assert!(text.contains("skyfix_stage_seconds_count{stage=\"retrieval\"} 2"));
        assert!(text.contains("skyfix_fixes_total{kind=\"refined\"} 1"));
        assert!(text.contains("skyfix_frames_total{outcome=\"out\"} 1"));
        // Every sample line is `name{labels} value` or `name value`.
        for l in text.lines().filter(|l| !l.starts_with('#')) {
            let v = l.rsplit(' ').next().unwrap();
            assert!(v.parse::<f64>().is_ok(), "{l}");
        }
        let h = st.health(&json!({"gallery": "g", "model": "m"}));
        assert_eq!(h["frames"]["out"], 1);
        assert!(h["last_fix_age_s"].as_f64().unwrap() < 10.0);
    }
}
