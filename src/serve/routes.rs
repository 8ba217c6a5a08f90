//! The HTTP side of the server: connections (with spare ones for status), the routes, and
//! `POST /locate`'s upload and query parameters.

use super::*;

/// Connections beyond [`MAX_CONNECTIONS`] still served for `/health` and `/metrics`.
const SPARE_CONNECTIONS: usize = 8;
/// How long a spare connection's request may take to arrive.
const SPARE_HEAD_TIME: Duration = Duration::from_secs(2);

/// Accepts connections, each served on a thread of its own (at most [`MAX_CONNECTIONS`]);
/// beyond them a few more are answered for status only (`/health`, `/metrics`), so that a
/// server whose upload slots are all taken still says how it is; the rest get 503.
pub(super) fn accept(listener: TcpListener, shared: Arc<Shared>) {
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
/// flags: `near`, `radius-m`, `heading-deg`, `altitude-m`, `footprint-m`, `hfov-deg`,
/// `look-deg`),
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
            "look-deg" => o.query.look = Some(crate::localize::look::Look::parse("look-deg", v)?),
            "time-s" => {
                let t = num("time-s")?;
                time_s = Some(number("time-s", t, Bound::Incl(-MAX_TIME_S), Bound::Incl(MAX_TIME_S))?);
            }
            _ => {
                return Err(Error::invalid(
                    "query parameter",
                    k,
                    "unknown (name, near, radius-m, heading-deg, altitude-m, footprint-m, hfov-deg, look-deg, time-s)",
                ))
            }
        }
    }
    o.validate()?;
    Ok((o, name, time_s))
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
        let (o, name, t) = q(&[
            ("name", "a.jpg"),
            ("near", "50.8,-0.1"),
            ("time-s", "12"),
            ("look-deg", "4,-2.5"),
        ])
        .unwrap();
        assert_eq!(
            (name.as_str(), t, o.near),
            ("a.jpg", Some(12.0), Some((50.8, -0.1)))
        );
        let l = o.query.look.unwrap();
        assert_eq!((l.forward_deg, l.right_deg), (4.0, -2.5));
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
            (("look-deg", "4"), "look-deg"),
            (("look-deg", "95,0"), "look-deg"),
        ] {
            let e = q(&[bad]).unwrap_err();
            assert_eq!(e.kind(), crate::ErrorKind::InvalidValue);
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
