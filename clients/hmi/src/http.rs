//! A small HTTP/1.1 server: one request per connection (`Connection: close`), a bounded head
//! and body, and the WebSocket upgrade on the same port.
//!
//! Why not a framework: the page is one document, a script, a style sheet and a handful of
//! JSON endpoints, and the WebSocket needs the connection's own `TcpStream` (a read timeout so
//! one thread can both push state and read the browser's messages), which the servers that
//! hand over an upgraded connection hide behind a boxed stream. The request head is parsed by
//! `httparse` (already in the tree under tungstenite), the WebSocket framing is tungstenite's.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

/// Largest request head.
pub const MAX_HEAD: usize = 16 * 1024;
/// Largest request body.
pub const MAX_BODY: usize = 64 * 1024;
/// How long a browser may take to send its request (all of it).
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);

/// One request.
#[derive(Debug)]
pub struct Request {
    /// `GET`, `POST`, ...
    pub method: String,
    /// The path without the query.
    pub path: String,
    /// Header names in lower case.
    pub headers: Vec<(String, String)>,
    /// The body (`Content-Length` bytes).
    pub body: Vec<u8>,
    /// The browser's address.
    pub peer: SocketAddr,
}

impl Request {
    /// The first header `name` (lower case).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(n, _)| n == name).map(|(_, v)| v.as_str())
    }

    /// The value of cookie `name`.
    pub fn cookie(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .filter(|(n, _)| n == "cookie")
            .flat_map(|(_, v)| v.split(';'))
            .filter_map(|c| c.trim().split_once('='))
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v)
    }

    /// Whether `Origin` names this server (scheme `http` or `https`, the authority of `Host`):
    /// a page of another site cannot make the browser send a mutating request or open the
    /// WebSocket with this site's cookie and pass this check. A request without `Origin` fails
    /// it (browsers send it on every POST and WebSocket handshake).
    pub fn same_origin(&self) -> bool {
        let (Some(origin), Some(host)) = (self.header("origin"), self.header("host")) else {
            return false;
        };
        let authority = origin.strip_prefix("http://").or_else(|| origin.strip_prefix("https://"));
        authority.is_some_and(|a| a.eq_ignore_ascii_case(host))
    }
}

/// Why a request could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The connection failed or timed out.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// Not HTTP, too large, or closed early: answered with this status and text.
    #[error("{1}")]
    Bad(u16, String),
}

/// Reads one request from `stream`, all of it within `within` (a client that trickles its
/// bytes does not hold the connection longer).
pub fn read_request(stream: &mut TcpStream, peer: SocketAddr, within: Duration) -> Result<Request, ReadError> {
    let deadline = Instant::now() + within;
    let read = |stream: &mut TcpStream, chunk: &mut [u8]| -> std::io::Result<usize> {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(std::io::ErrorKind::TimedOut.into());
        }
        stream.set_read_timeout(Some(left))?;
        stream.read(chunk)
    };
    let mut buf = Vec::with_capacity(2048);
    let mut chunk = [0u8; 4096];
    loop {
        let n = read(stream, &mut chunk)?;
        if n == 0 {
            return Err(ReadError::Bad(400, "the connection closed inside the request".into()));
        }
        buf.extend_from_slice(&chunk[..n]);
        let mut headers = [httparse::EMPTY_HEADER; 64];
        let mut req = httparse::Request::new(&mut headers);
        match req.parse(&buf) {
            Ok(httparse::Status::Complete(head_len)) => {
                let method = req.method.unwrap_or("").to_owned();
                let target = req.path.unwrap_or("/");
                let path = target.split('?').next().unwrap_or("/").to_owned();
                let headers: Vec<(String, String)> = req
                    .headers
                    .iter()
                    .map(|h| (h.name.to_ascii_lowercase(), String::from_utf8_lossy(h.value).into_owned()))
                    .collect();
                let len = match headers.iter().find(|(n, _)| n == "content-length") {
                    None => 0,
                    Some((_, v)) => {
                        v.trim().parse::<usize>().map_err(|_| ReadError::Bad(400, "bad Content-Length".into()))?
                    }
                };
                if headers.iter().any(|(n, _)| n == "transfer-encoding") {
                    return Err(ReadError::Bad(411, "send a Content-Length".into()));
                }
                if len > MAX_BODY {
                    return Err(ReadError::Bad(413, format!("a body of at most {MAX_BODY} bytes")));
                }
                let mut body = buf.split_off(head_len);
                while body.len() < len {
                    let n = read(stream, &mut chunk)?;
                    if n == 0 {
                        return Err(ReadError::Bad(400, "the connection closed inside the body".into()));
                    }
                    body.extend_from_slice(&chunk[..n]);
                }
                body.truncate(len);
                return Ok(Request { method, path, headers, body, peer });
            }
            Ok(httparse::Status::Partial) if buf.len() < MAX_HEAD => continue,
            Ok(httparse::Status::Partial) => return Err(ReadError::Bad(431, "request head too large".into())),
            Err(e) => return Err(ReadError::Bad(400, format!("not an HTTP request: {e}"))),
        }
    }
}

/// A response.
#[derive(Debug)]
pub struct Response {
    /// Status code.
    pub status: u16,
    /// Content type.
    pub content_type: &'static str,
    /// Extra headers.
    pub headers: Vec<(&'static str, String)>,
    /// Body.
    pub body: Vec<u8>,
}

impl Response {
    /// `status` with a JSON body.
    pub fn json(status: u16, v: &serde_json::Value) -> Response {
        Response {
            status,
            content_type: "application/json",
            headers: Vec::new(),
            body: serde_json::to_vec(v).unwrap_or_default(),
        }
    }

    /// `status` with `{"error": message}`.
    pub fn error(status: u16, message: &str) -> Response {
        Response::json(status, &serde_json::json!({ "error": message }))
    }

    /// 200 with a static document.
    pub fn file(content_type: &'static str, body: &str) -> Response {
        Response { status: 200, content_type, headers: Vec::new(), body: body.as_bytes().to_vec() }
    }

    /// Adds a header.
    pub fn with(mut self, name: &'static str, value: String) -> Response {
        self.headers.push((name, value));
        self
    }

    /// Writes it to `stream`.
    pub fn write(&self, stream: &mut impl Write) -> std::io::Result<()> {
        let mut head = format!(
            "HTTP/1.1 {} {}\r\nContent-Type: {}\r\nContent-Length: {}\r\nConnection: close\r\n\
             Cache-Control: no-store\r\nX-Content-Type-Options: nosniff\r\nX-Frame-Options: DENY\r\n\
             Content-Security-Policy: default-src 'self'; connect-src 'self'; frame-ancestors 'none'\r\n",
            self.status,
            reason(self.status),
            self.content_type,
            self.body.len()
        );
        for (n, v) in &self.headers {
            head.push_str(&format!("{n}: {v}\r\n"));
        }
        head.push_str("\r\n");
        stream.write_all(head.as_bytes())?;
        stream.write_all(&self.body)?;
        stream.flush()
    }
}

fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        400 => "Bad Request",
        401 => "Unauthorized",
        403 => "Forbidden",
        404 => "Not Found",
        405 => "Method Not Allowed",
        409 => "Conflict",
        411 => "Length Required",
        413 => "Payload Too Large",
        415 => "Unsupported Media Type",
        422 => "Unprocessable Content",
        429 => "Too Many Requests",
        431 => "Request Header Fields Too Large",
        502 => "Bad Gateway",
        503 => "Service Unavailable",
        _ => "",
    }
}

/// Completes the WebSocket handshake of `req` on `stream` (`Err`: not a valid upgrade).
pub fn accept_websocket(req: &Request, stream: &mut TcpStream) -> Result<(), String> {
    let upgrade = req.header("upgrade").is_some_and(|u| u.eq_ignore_ascii_case("websocket"));
    let key = req.header("sec-websocket-key").ok_or("no Sec-WebSocket-Key")?;
    if !upgrade || req.method != "GET" || req.header("sec-websocket-version") != Some("13") {
        return Err("not a WebSocket (version 13) upgrade".into());
    }
    let accept = tungstenite::handshake::derive_accept_key(key.trim().as_bytes());
    let head = format!(
        "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {accept}\r\n\r\n"
    );
    stream.write_all(head.as_bytes()).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::TcpListener;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;

    #[test]
    fn a_request_trickled_byte_by_byte_is_cut_off_at_its_deadline() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let still_sending = Arc::new(AtomicBool::new(true));
        let flag = still_sending.clone();
        // One byte of a request head every 100 ms, for 60 s unless cut off: never a whole head.
        let client = std::thread::spawn(move || {
            let mut s = TcpStream::connect(addr).unwrap();
            for _ in 0..600 {
                if s.write_all(b"G").is_err() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
            flag.store(false, Ordering::SeqCst);
        });
        let (mut stream, peer) = listener.accept().unwrap();
        let r = read_request(&mut stream, peer, Duration::from_millis(500));
        assert!(still_sending.load(Ordering::SeqCst), "the read waited for the client to give up");
        assert!(
            matches!(&r, Err(ReadError::Io(e)) if matches!(e.kind(), std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock)),
            "{r:?}"
        );
        drop(stream);
        client.join().unwrap();
    }
}
