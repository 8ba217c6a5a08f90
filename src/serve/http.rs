//! A small HTTP/1.1 server side on `std::net`: a request's head is read up to a limit, its
//! body only when its `Content-Length` is within the limit (a larger one is refused with
//! 413 before a byte of it is read, and an `Expect: 100-continue` client never sends it),
//! and every answer carries a `Content-Length`. Chunked bodies are refused (411): a photo
//! upload knows its size. Connections are kept alive unless the client says otherwise.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::time::Duration;

/// Longest request head (request line and headers), bytes.
pub const MAX_HEAD: usize = 16 * 1024;
/// Most headers a request may have.
const MAX_HEADERS: usize = 64;
/// How long an idle keep-alive connection, or a stalled request, is waited for.
pub const IO_TIMEOUT: Duration = Duration::from_secs(10);

/// A parsed request with its body.
#[derive(Debug)]
pub struct Request {
    pub method: String,
    /// The path, without the query.
    pub path: String,
    /// Query parameters, percent-decoded, in order.
    pub query: Vec<(String, String)>,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
    /// The client asked to close the connection after this request (or speaks HTTP/1.0).
    pub close: bool,
}

impl Request {
    /// The first header called `name` (case-insensitive).
    pub fn header(&self, name: &str) -> Option<&str> {
        header(&self.headers, name)
    }
}

fn header<'a>(headers: &'a [(String, String)], name: &str) -> Option<&'a str> {
    headers
        .iter()
        .find(|(k, _)| k.eq_ignore_ascii_case(name))
        .map(|(_, v)| v.as_str())
}

/// An answer.
#[derive(Debug, Clone)]
pub struct Response {
    pub status: u16,
    pub content_type: &'static str,
    pub body: Vec<u8>,
    /// Extra headers (`Allow`, `Retry-After`).
    pub headers: Vec<(&'static str, String)>,
}

impl Response {
    pub fn json(status: u16, v: &serde_json::Value) -> Response {
        let mut v = v.clone();
        crate::json::tidy(&mut v);
        let mut body = v.to_string().into_bytes();
        body.push(b'\n');
        Response {
            status,
            content_type: "application/json",
            body,
            headers: Vec::new(),
        }
    }

    /// `{"error": why}` with `status`.
    pub fn error(status: u16, why: impl std::fmt::Display) -> Response {
        Response::json(status, &serde_json::json!({ "error": why.to_string() }))
    }

    pub fn text(status: u16, content_type: &'static str, body: String) -> Response {
        Response {
            status,
            content_type,
            body: body.into_bytes(),
            headers: Vec::new(),
        }
    }
}

/// Why a request could not be read: the answer to send (then the connection closes), or
/// nothing when the client went away.
#[derive(Debug)]
pub enum ReadError {
    Respond(Response),
    Closed,
}

fn bad(status: u16, why: impl std::fmt::Display) -> ReadError {
    ReadError::Respond(Response::error(status, why))
}

/// Reads one request from `r` (writing `100 Continue` to `w` when the client waits for
/// it); a body longer than `max_body` bytes is refused before it is read.
pub fn read_request<R: BufRead, W: Write>(
    r: &mut R,
    w: &mut W,
    max_body: u64,
) -> Result<Request, ReadError> {
    let head = read_head(r)?;
    let mut lines = head.split("\r\n");
    let request_line = lines.next().unwrap_or_default();
    let parts: Vec<&str> = request_line.split(' ').collect();
    let [method, target, version] = parts[..] else {
        return Err(bad(400, "malformed request line"));
    };
    if !version.starts_with("HTTP/1.") {
        return Err(bad(
            505,
            format!("{version} is not supported (HTTP/1.1 is)"),
        ));
    }
    let mut headers = Vec::new();
    for line in lines.filter(|l| !l.is_empty()) {
        let Some((k, v)) = line.split_once(':') else {
            return Err(bad(400, "malformed header line"));
        };
        headers.push((k.trim().to_string(), v.trim().to_string()));
    }
    if headers.len() > MAX_HEADERS {
        return Err(bad(431, format!("more than {MAX_HEADERS} headers")));
    }
    let len = body_length(&headers, max_body)?;
    let connection = header(&headers, "connection").unwrap_or_default();
    let close = connection.eq_ignore_ascii_case("close")
        || (version == "HTTP/1.0" && !connection.eq_ignore_ascii_case("keep-alive"));
    if len > 0 && header(&headers, "expect").is_some_and(|e| e.eq_ignore_ascii_case("100-continue"))
    {
        w.write_all(b"HTTP/1.1 100 Continue\r\n\r\n")
            .and_then(|_| w.flush())
            .map_err(|_| ReadError::Closed)?;
    }
    let mut body = Vec::with_capacity(len as usize);
    r.by_ref()
        .take(len)
        .read_to_end(&mut body)
        .map_err(|_| ReadError::Closed)?;
    if (body.len() as u64) < len {
        return Err(ReadError::Closed);
    }
    let (path, query) = match target.split_once('?') {
        Some((p, q)) => (p, parse_query(q)?),
        None => (target, Vec::new()),
    };
    Ok(Request {
        method: method.to_string(),
        path: percent_decode(path).ok_or_else(|| bad(400, "malformed path"))?,
        query,
        headers,
        body,
        close,
    })
}

/// The request head, up to the empty line, at most [`MAX_HEAD`] bytes.
fn read_head<R: BufRead>(r: &mut R) -> Result<String, ReadError> {
    let mut head = Vec::new();
    loop {
        let mut line = Vec::new();
        let room = (MAX_HEAD - head.len()) as u64 + 1;
        let n = r
            .by_ref()
            .take(room)
            .read_until(b'\n', &mut line)
            .map_err(|_| ReadError::Closed)?;
        if n == 0 {
            return Err(ReadError::Closed);
        }
        head.extend_from_slice(&line);
        if head.len() > MAX_HEAD {
            return Err(bad(431, format!("request head over {MAX_HEAD} bytes")));
        }
        // Leading empty lines before a request line are allowed (RFC 9112 2.2).
        if line == b"\r\n" || line == b"\n" {
            if head.len() == line.len() {
                head.clear();
                continue;
            }
            break;
        }
    }
    let text = String::from_utf8(head).map_err(|_| bad(400, "request head is not UTF-8"))?;
    Ok(text.replace("\r\n", "\n").replace('\n', "\r\n"))
}

/// The body's length from `Content-Length`, refused above `max_body` (413) or when the
/// body is chunked (411).
fn body_length(headers: &[(String, String)], max_body: u64) -> Result<u64, ReadError> {
    if header(headers, "transfer-encoding").is_some() {
        return Err(bad(
            411,
            "chunked bodies are not accepted: send a Content-Length",
        ));
    }
    let lens: Vec<&str> = headers
        .iter()
        .filter(|(k, _)| k.eq_ignore_ascii_case("content-length"))
        .map(|(_, v)| v.as_str())
        .collect();
    // RFC 9110 8.6: 1*DIGIT. Rust's parse would also take a sign ("+5").
    let digits = |v: &str| !v.is_empty() && v.bytes().all(|b| b.is_ascii_digit());
    let len = match lens.as_slice() {
        [] => 0,
        [one] => one
            .parse::<u64>()
            .ok()
            .filter(|_| digits(one))
            .ok_or_else(|| bad(400, format!("Content-Length '{one}' is not a number")))?,
        _ => return Err(bad(400, "several Content-Length headers")),
    };
    if len > max_body {
        return Err(bad(
            413,
            format!("body of {len} bytes is over the limit of {max_body} bytes"),
        ));
    }
    Ok(len)
}

/// `a=1&b=x%2Fy` as pairs, percent- and `+`-decoded.
fn parse_query(q: &str) -> Result<Vec<(String, String)>, ReadError> {
    q.split('&')
        .filter(|p| !p.is_empty())
        .map(|p| {
            let (k, v) = p.split_once('=').unwrap_or((p, ""));
            let dec = |s: &str| percent_decode(&s.replace('+', " "));
            match (dec(k), dec(v)) {
                (Some(k), Some(v)) => Ok((k, v)),
                _ => Err(bad(400, format!("malformed query parameter '{p}'"))),
            }
        })
        .collect()
}

/// `%XX` escapes decoded; None for a bad escape or bytes that are not UTF-8.
pub fn percent_decode(s: &str) -> Option<String> {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' {
            let hex = std::str::from_utf8(b.get(i + 1..i + 3)?).ok()?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(b[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        400 => "Bad Request",
        404 => "Not Found",
        405 => "Method Not Allowed",
        408 => "Request Timeout",
        411 => "Length Required",
        413 => "Content Too Large",
        415 => "Unsupported Media Type",
        422 => "Unprocessable Content",
        431 => "Request Header Fields Too Large",
        500 => "Internal Server Error",
        503 => "Service Unavailable",
        504 => "Gateway Timeout",
        505 => "HTTP Version Not Supported",
        _ => "",
    }
}

/// Writes `resp` (with `Connection: close` when `close`).
pub fn write_response<W: Write>(w: &mut W, resp: &Response, close: bool) -> std::io::Result<()> {
    let mut head = format!(
        "HTTP/1.1 {} {}\r\nContent-Type: {}\r\nContent-Length: {}\r\n",
        resp.status,
        reason(resp.status),
        resp.content_type,
        resp.body.len()
    );
    for (k, v) in &resp.headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    head.push_str(if close {
        "Connection: close\r\n\r\n"
    } else {
        "Connection: keep-alive\r\n\r\n"
    });
    w.write_all(head.as_bytes())?;
    w.write_all(&resp.body)?;
    w.flush()
}

/// The first file of a `multipart/form-data` body (what `curl -F file=@photo.jpg` and HTML
/// forms send) given the request's `Content-Type`: the bytes of the first part that has a
/// `filename` or an `image/*` type, else of the first part. None when the type is not
/// multipart or the body does not follow its boundary.
pub fn multipart_file<'a>(content_type: &str, body: &'a [u8]) -> Option<&'a [u8]> {
    let (kind, params) = content_type.split_once(';')?;
    if !kind.trim().eq_ignore_ascii_case("multipart/form-data") {
        return None;
    }
    let boundary = params.split(';').find_map(|p| {
        let (k, v) = p.split_once('=')?;
        k.trim()
            .eq_ignore_ascii_case("boundary")
            .then(|| v.trim().trim_matches('"'))
    })?;
    if boundary.is_empty() || boundary.len() > 70 {
        return None;
    }
    let delim = format!("--{boundary}");
    let next = format!("\r\n--{boundary}");
    let mut rest = body.strip_prefix(delim.as_bytes())?;
    let mut first = None;
    while let Some(r) = rest.strip_prefix(b"\r\n") {
        let head_end = memchr::memmem::find(r, b"\r\n\r\n")?;
        let head = String::from_utf8_lossy(&r[..head_end]).to_ascii_lowercase();
        let content = &r[head_end + 4..];
        let end = memchr::memmem::find(content, next.as_bytes())?;
        let part = &content[..end];
        if head.contains("filename=") || head.contains("content-type: image/") {
            return Some(part);
        }
        first.get_or_insert(part);
        rest = &content[end + 2 + delim.len()..];
    }
    first
}

/// The time a request's head may take to arrive, from the first wait for it.
pub const HEAD_TIME: Duration = Duration::from_secs(10);
/// The slowest a body may come, bytes per second: a request may take [`HEAD_TIME`] plus
/// its size at this rate (a 64 MiB upload: 17 minutes), never longer; a client that sends
/// a byte a second (slowloris) is cut off after [`HEAD_TIME`].
pub const MIN_RATE_BPS: f64 = 64.0 * 1024.0;

/// The read side of a connection with a whole-request deadline (the per-read timeout
/// alone lets a client hold a connection forever with a byte every few seconds).
struct Timed {
    s: TcpStream,
    start: std::time::Instant,
    read: u64,
    head_time: Duration,
}

impl Timed {
    fn new(s: TcpStream, head_time: Duration) -> Timed {
        Timed {
            s,
            start: std::time::Instant::now(),
            read: 0,
            head_time,
        }
    }

    /// Starts the deadline of the next request.
    fn restart(&mut self) {
        (self.start, self.read) = (std::time::Instant::now(), 0);
    }
}

impl Read for Timed {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let allowed = self.head_time + Duration::from_secs_f64(self.read as f64 / MIN_RATE_BPS);
        let left = allowed.saturating_sub(self.start.elapsed());
        if left.is_zero() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                "request too slow",
            ));
        }
        self.s.set_read_timeout(Some(left.min(IO_TIMEOUT)))?;
        let n = self.s.read(buf)?;
        self.read += n as u64;
        Ok(n)
    }
}

/// Serves one connection: requests are read and answered by `handle` until the client
/// closes, asks to close, is too slow (see [`MIN_RATE_BPS`]), or a request cannot be read
/// (answered, then closed).
pub fn serve_connection(
    stream: TcpStream,
    max_body: u64,
    mut handle: impl FnMut(Request) -> Response,
) {
    let _ = stream.set_write_timeout(Some(IO_TIMEOUT));
    let _ = stream.set_nodelay(true);
    let Ok(mut w) = stream.try_clone() else {
        return;
    };
    let mut r = BufReader::new(Timed::new(stream, HEAD_TIME));
    loop {
        r.get_mut().restart();
        match read_request(&mut r, &mut w, max_body) {
            Ok(req) => {
                let close = req.close;
                let resp = handle(req);
                if write_response(&mut w, &resp, close).is_err() || close {
                    return;
                }
            }
            Err(ReadError::Respond(resp)) => {
                let _ = write_response(&mut w, &resp, true);
                linger(&mut w, &mut r.get_mut().s);
                return;
            }
            Err(ReadError::Closed) => return,
        }
    }
}

/// Serves one bodiless request within `head_time` on a connection beyond the server's
/// limit: `handle` answers it (a status request) or refuses it; a request with a body, or
/// one that cannot be read, gets `refused`. The connection is closed after.
pub fn serve_spare(
    stream: TcpStream,
    head_time: Duration,
    refused: &Response,
    handle: impl FnOnce(Request) -> Response,
) {
    let _ = stream.set_write_timeout(Some(IO_TIMEOUT));
    let Ok(mut w) = stream.try_clone() else {
        return;
    };
    let mut r = BufReader::new(Timed::new(stream, head_time));
    let resp = match read_request(&mut r, &mut w, 0) {
        Ok(req) => handle(req),
        Err(_) => refused.clone(),
    };
    let _ = write_response(&mut w, &resp, true);
    linger(&mut w, &mut r.get_mut().s);
}

/// Most a refused request's body is read (and thrown away) for, after the answer.
const LINGER: Duration = Duration::from_secs(2);
const LINGER_BYTES: usize = 64 << 20;

/// After refusing a request whose body was not read, stops writing and reads (and throws
/// away) what the client still sends, so that closing does not reset the connection before
/// the client has read the answer (a close with unread data sends a reset, and the client
/// may lose the answer with it); never longer than [`LINGER`] or more than 64 MiB.
fn linger(w: &mut TcpStream, r: &mut TcpStream) {
    let _ = w.shutdown(std::net::Shutdown::Write);
    let _ = r.set_read_timeout(Some(Duration::from_millis(200)));
    let t0 = std::time::Instant::now();
    let mut buf = [0u8; 64 * 1024];
    let mut seen = 0usize;
    while seen < LINGER_BYTES && t0.elapsed() < LINGER {
        match r.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => seen += n,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(raw: &[u8], max: u64) -> (Result<Request, ReadError>, Vec<u8>) {
        let mut out = Vec::new();
        let r = read_request(&mut std::io::Cursor::new(raw), &mut out, max);
        (r, out)
    }

    fn status(r: Result<Request, ReadError>) -> u16 {
        match r {
            Err(ReadError::Respond(resp)) => resp.status,
            Ok(_) => 200,
            Err(ReadError::Closed) => 0,
        }
    }

    #[test]
    fn a_post_with_query_and_body() {
        let raw = b"POST /locate?name=a%2Fb.jpg&near=1,2&x=a+b HTTP/1.1\r\nHost: h\r\nContent-Length: 3\r\n\r\nabcGET";
        let (r, out) = parse(raw, 10);
        let r = r.unwrap();
        assert_eq!((r.method.as_str(), r.path.as_str()), ("POST", "/locate"));
        assert_eq!(r.query[0], ("name".into(), "a/b.jpg".into()));
        assert_eq!(r.query[2], ("x".into(), "a b".into()));
        assert_eq!(r.body, b"abc");
        assert!(!r.close && out.is_empty());
    }

    #[test]
    fn limits_are_enforced_before_the_body() {
        let raw = b"POST /locate HTTP/1.1\r\nContent-Length: 11\r\nExpect: 100-continue\r\n\r\n";
        let (r, out) = parse(raw, 10);
        assert_eq!(status(r), 413);
        assert!(out.is_empty(), "no 100 Continue for a refused body");
        let raw = b"POST / HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n";
        assert_eq!(status(parse(raw, 10).0), 411);
        for len in ["x", "+5", "-1", "5x", "0x5", "99999999999999999999"] {
            let raw = format!("POST / HTTP/1.1\r\nContent-Length: {len}\r\n\r\n12345");
            assert_eq!(status(parse(raw.as_bytes(), 10).0), 400, "{len}");
        }
        let mut big = b"GET / HTTP/1.1\r\nX: ".to_vec();
        big.extend(std::iter::repeat_n(b'a', MAX_HEAD));
        big.extend(b"\r\n\r\n");
        assert_eq!(status(parse(&big, 10).0), 431);
        assert_eq!(status(parse(b"garbage\r\n\r\n", 10).0), 400);
        assert_eq!(status(parse(b"GET / HTTP/2\r\n\r\n", 10).0), 505);
        // A body shorter than announced: the client went away.
        let raw = b"POST / HTTP/1.1\r\nContent-Length: 5\r\n\r\nab";
        assert_eq!(status(parse(raw, 10).0), 0);
    }

    #[test]
    fn continue_is_sent_to_a_waiting_client_and_close_is_honoured() {
        let raw = b"POST / HTTP/1.1\r\nContent-Length: 2\r\nExpect: 100-continue\r\nConnection: close\r\n\r\nab";
        let (r, out) = parse(raw, 10);
        assert!(r.unwrap().close);
        assert_eq!(out, b"HTTP/1.1 100 Continue\r\n\r\n");
        let (r, _) = parse(b"GET /health HTTP/1.0\r\n\r\n", 10);
        assert!(r.unwrap().close);
    }

    #[test]
    fn responses_carry_their_length() {
        let mut out = Vec::new();
        write_response(&mut out, &Response::error(404, "no route"), false).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert!(text.starts_with("HTTP/1.1 404 Not Found\r\n"), "{text}");
        assert!(text.contains("Content-Length: 21\r\n"), "{text}");
        assert!(text.ends_with("{\"error\":\"no route\"}\n"), "{text}");
    }

    #[test]
    fn the_file_of_a_form_upload_is_found() {
        let body = b"--XyZ\r\nContent-Disposition: form-data; name=\"note\"\r\n\r\nhello\r\n--XyZ\r\nContent-Disposition: form-data; name=\"file\"; filename=\"a.jpg\"\r\nContent-Type: image/jpeg\r\n\r\n\xFF\xD8\xFF\r\n--x\xFF\xD9\r\n--XyZ--\r\n";
        let ct = "multipart/form-data; boundary=XyZ";
        assert_eq!(
            multipart_file(ct, body),
            Some(&b"\xFF\xD8\xFF\r\n--x\xFF\xD9"[..])
        );
        assert_eq!(multipart_file("image/jpeg", body), None);
        assert_eq!(multipart_file(ct, b"garbage"), None);
        assert_eq!(
            multipart_file("multipart/form-data; boundary=\"XyZ\"", body).map(<[u8]>::len),
            Some(10)
        );
    }
}
