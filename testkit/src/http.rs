//! Just enough HTTP/1.1 for tests of `coin watch`: a GET, and a stream of server-sent events
//! read for a bounded time, over loopback only.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};

/// An answer: its status, headers (names in lower case) and body.
#[derive(Debug)]
pub struct Answer {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Answer {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(n, _)| n == name).map(|(_, v)| v.as_str())
    }

    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }

    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| panic!("not JSON ({e}): {}", self.text()))
    }
}

fn connect(addr: SocketAddr) -> anyhow::Result<TcpStream> {
    assert!(addr.ip().is_loopback(), "tests talk to loopback only, not {addr}");
    let s = TcpStream::connect_timeout(&addr, Duration::from_secs(5)).with_context(|| format!("connecting to {addr}"))?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    Ok(s)
}

fn head(r: &mut impl BufRead) -> anyhow::Result<(u16, Vec<(String, String)>)> {
    let mut line = String::new();
    r.read_line(&mut line)?;
    let status = line.split_whitespace().nth(1).and_then(|s| s.parse().ok()).with_context(|| format!("a status line, not {line:?}"))?;
    let mut headers = Vec::new();
    loop {
        line.clear();
        r.read_line(&mut line)?;
        let l = line.trim_end();
        if l.is_empty() {
            return Ok((status, headers));
        }
        if let Some((n, v)) = l.split_once(':') {
            headers.push((n.trim().to_ascii_lowercase(), v.trim().to_string()));
        }
    }
}

/// `method path` at `addr`, the connection closed after the answer.
pub fn request(addr: SocketAddr, method: &str, path: &str) -> anyhow::Result<Answer> {
    let mut s = connect(addr)?;
    write!(s, "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: 0\r\n\r\n")?;
    let mut r = BufReader::new(s);
    let (status, headers) = head(&mut r)?;
    let mut body = Vec::new();
    r.read_to_end(&mut body)?;
    let chunked = headers.iter().any(|(n, v)| n == "transfer-encoding" && v.contains("chunked"));
    Ok(Answer { status, headers, body: if chunked { unchunk(&body)? } else { body } })
}

pub fn get(addr: SocketAddr, path: &str) -> anyhow::Result<Answer> {
    request(addr, "GET", path)
}

fn unchunk(mut b: &[u8]) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    loop {
        let end = b.windows(2).position(|w| w == b"\r\n").context("a chunk size")?;
        let size = usize::from_str_radix(std::str::from_utf8(&b[..end])?.trim(), 16)?;
        if size == 0 {
            return Ok(out);
        }
        out.extend_from_slice(b.get(end + 2..end + 2 + size).context("a whole chunk")?);
        b = &b[end + 4 + size..];
    }
}

/// One server-sent event.
#[derive(Debug, Clone)]
pub struct SseEvent {
    pub event: String,
    pub data: String,
}

/// Reads the events of `path` at `addr` until `done` says so, for at most `patience`.
pub fn events(addr: SocketAddr, path: &str, patience: Duration, mut done: impl FnMut(&SseEvent) -> bool) -> anyhow::Result<Vec<SseEvent>> {
    let mut s = connect(addr)?;
    // HTTP/1.0: the stream comes as it is, ended by the connection's end, not in chunks.
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\nAccept: text/event-stream\r\n\r\n")?;
    let mut r = BufReader::new(s);
    let (status, headers) = head(&mut r)?;
    if status != 200 || !headers.iter().any(|(n, v)| n == "content-type" && v.starts_with("text/event-stream")) {
        bail!("{path} answered {status} {headers:?}, not an event stream");
    }
    let deadline = Instant::now() + patience;
    let (mut got, mut event, mut data) = (Vec::new(), String::new(), String::new());
    let mut line = String::new();
    while Instant::now() < deadline {
        line.clear();
        if r.read_line(&mut line)? == 0 {
            break;
        }
        let l = line.trim_end_matches(['\r', '\n']);
        if let Some(v) = l.strip_prefix("event:") {
            event = v.trim().to_string();
        } else if let Some(v) = l.strip_prefix("data:") {
            data.push_str(v.strip_prefix(' ').unwrap_or(v));
        } else if l.is_empty() && !data.is_empty() {
            let e = SseEvent { event: std::mem::take(&mut event), data: std::mem::take(&mut data) };
            let stop = done(&e);
            got.push(e);
            if stop {
                return Ok(got);
            }
        }
    }
    bail!("the events of {path} did not end what was waited for within {patience:?} ({} events)", got.len())
}

/// A `coin watch` a test started, on a free loopback port; killed when dropped, so a failing
/// test leaves no watcher behind.
pub struct Watcher {
    pub child: Child,
    pub addr: SocketAddr,
}

impl Watcher {
    /// Ends it as a launcher would (SIGTERM); whether it ended cleanly.
    pub fn stop(mut self) -> bool {
        crate::signal(self.child.id(), "TERM");
        self.child.wait().is_ok_and(|s| s.success())
    }
}

impl Drop for Watcher {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts `c` (a `coin watch` command) on a free loopback port and waits until it serves.
pub fn spawn_watcher(c: &mut Command) -> Watcher {
    let mut child = c.args(["--bind", "127.0.0.1:0"]).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().expect("coin watch starts");
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("piped")).read_line(&mut line).expect("its first line");
    let addr = line.trim().strip_prefix("watching at http://").and_then(|a| a.trim_end_matches('/').parse().ok());
    let Some(addr) = addr else {
        let _ = child.kill();
        panic!("coin watch said {line:?}, not its address");
    };
    Watcher { child, addr }
}
