//! The small static file server behind `eigenlight view`: it answers only
//! the files of one exported folder, held in memory, on a loopback address.
//!
//! How it keeps slow clients from locking others out is told at [`serve`].

use super::export::WebFile;
use crate::{Error, Result};
use std::cmp::Reverse;
use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Write};
use std::net::{IpAddr, TcpListener, TcpStream};
use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// The most bytes of a request head (request line and headers) accepted.
pub const MAX_REQUEST_HEAD: usize = 32 * 1024;
/// Requests answered at once, all clients together; more wait for a slot
/// (see [`SLOT_WAIT`]).
pub const MAX_CONNECTIONS: usize = 64;
/// Requests answered at once for one client address; more wait for a slot
/// (see [`SLOT_WAIT`]).
pub const MAX_CONNECTIONS_PER_CLIENT: usize = 8;
/// The longest a request whose head is read waits for an answering slot;
/// then it is refused with 503. At most [`MAX_PENDING_HEADS`] wait so, and
/// [`MAX_PENDING_HEADS_PER_CLIENT`] of one address; more are refused with
/// 503 at once.
pub const SLOT_WAIT: Duration = Duration::from_secs(10);
/// Connections still sending their request head, all clients together; a
/// new one beyond this drops the oldest of the address holding the most.
pub const MAX_PENDING_HEADS: usize = 256;
/// Connections from one client address still sending their request head; a
/// new one beyond this drops that address's oldest.
pub const MAX_PENDING_HEADS_PER_CLIENT: usize = 32;
/// The time a connection has, from being accepted, to send its whole request
/// head (a total, however the bytes trickle in); then it is answered 408.
pub const HEAD_DEADLINE: Duration = Duration::from_secs(10);
/// The time an answer may take to write, plus a second for every
/// [`RESPONSE_MIN_RATE`] bytes of it; a client reading slower is cut off.
pub const RESPONSE_DEADLINE: Duration = Duration::from_secs(30);
/// See [`RESPONSE_DEADLINE`]: bytes per second.
pub const RESPONSE_MIN_RATE: usize = 256 * 1024;
/// Connections accepted between two reads of the waiting heads: fewer than
/// [`MAX_PENDING_HEADS_PER_CLIENT`], so that every connection is read at
/// least once before newer ones from its address can push it out.
const ACCEPT_BATCH: usize = 16;
/// The pause between reads of the waiting heads when nothing happened.
const POLL_INTERVAL: Duration = Duration::from_millis(5);
/// How long, in all, a closed answer waits for the client's leftover bytes.
const LINGER: Duration = Duration::from_millis(500);

/// A folder's files held in memory, as the server answers them: only these
/// exact names are ever served.
#[derive(Debug, Clone, Default)]
pub struct Site {
    files: BTreeMap<String, Vec<u8>>,
    /// Port of a loopback bind: requests must then name a loopback `Host`
    /// (guards against DNS rebinding).
    loopback_port: Option<u16>,
}

impl Site {
    /// A site of in-memory files.
    pub fn from_files(files: Vec<WebFile>) -> Site {
        Site {
            files: files.into_iter().map(|f| (f.name, f.bytes)).collect(),
            loopback_port: None,
        }
    }

    /// Reads every regular file under `dir` (sub-folders too; links and
    /// names that are not plain UTF-8 are left out).
    pub fn from_dir(dir: &Path) -> Result<Site> {
        fn walk(dir: &Path, prefix: &str, out: &mut BTreeMap<String, Vec<u8>>) -> Result<()> {
            let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
            for entry in entries {
                let entry = entry.map_err(|e| Error::io(dir, e))?;
                let path = entry.path();
                let kind = entry.file_type().map_err(|e| Error::io(&path, e))?;
                let Some(name) = entry.file_name().to_str().map(str::to_string) else {
                    continue;
                };
                if name.starts_with('.') || !safe_segment(&name) {
                    continue;
                }
                let rel = format!("{prefix}{name}");
                if kind.is_dir() {
                    walk(&path, &format!("{rel}/"), out)?;
                } else if kind.is_file() {
                    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
                    out.insert(rel, bytes);
                }
            }
            Ok(())
        }
        let mut files = BTreeMap::new();
        walk(dir, "", &mut files)?;
        Ok(Site {
            files,
            loopback_port: None,
        })
    }

    /// Requires a loopback `Host` header (`127.0.0.1`, `localhost`, `[::1]`,
    /// with this port) on requests that carry one.
    pub fn require_loopback_host(&mut self, port: u16) {
        self.loopback_port = Some(port);
    }

    /// Names of the files served.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.files.keys().map(String::as_str)
    }

    /// The answer to one request head (request line and headers, without
    /// the body). Never panics, whatever the bytes.
    pub fn respond(&self, head: &[u8]) -> Response<'_> {
        let Ok(text) = std::str::from_utf8(head) else {
            return Response::error(400, "the request is not text");
        };
        let mut lines = text.split('\n').map(|l| l.strip_suffix('\r').unwrap_or(l));
        let request_line = lines.next().unwrap_or("");
        let mut parts = request_line.split(' ');
        let (Some(method), Some(target), Some(version), None) =
            (parts.next(), parts.next(), parts.next(), parts.next())
        else {
            return Response::error(400, "malformed request line");
        };
        if !version.starts_with("HTTP/1.") {
            return Response::error(505, "only HTTP/1.x is served");
        }
        let token = |s: &str| {
            !s.is_empty()
                && s.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"!#$%&'*+-.^_`|~".contains(&b))
        };
        if !token(method) {
            return Response::error(400, "malformed method");
        }
        let head_only = match method {
            "GET" => false,
            "HEAD" => true,
            _ => {
                let mut r = Response::error(405, "only GET and HEAD are allowed");
                r.allow = true;
                return r;
            }
        };
        if let Some(port) = self.loopback_port {
            for line in lines {
                if let Some((name, value)) = line.split_once(':')
                    && name.trim().eq_ignore_ascii_case("host")
                    && !loopback_host(value.trim(), port)
                {
                    return Response::error(403, "unexpected Host header");
                }
            }
        }
        let name = match resolve_path(target) {
            Ok(name) => name,
            Err(status) => return Response::error(status, "that path is not served"),
        };
        match self.files.get_key_value(&name) {
            Some((name, body)) => Response {
                status: 200,
                content_type: content_type(name),
                body,
                head_only,
                allow: false,
            },
            None => {
                let mut r = Response::error(404, "no such file");
                r.head_only = head_only;
                r
            }
        }
    }
}

fn loopback_host(value: &str, port: u16) -> bool {
    let with_port = |h: &str| value == h || value == format!("{h}:{port}");
    with_port("127.0.0.1") || with_port("localhost") || with_port("[::1]")
}

/// Whether one path segment may name a served file.
fn safe_segment(s: &str) -> bool {
    !s.is_empty()
        && s != "."
        && s != ".."
        && !s
            .chars()
            .any(|c| c.is_control() || matches!(c, '\\' | ':' | '/'))
}

/// The file name a request target asks for (`/` is `index.html`; query and
/// fragment are ignored), or the status to refuse it with: 400 for a
/// malformed target, 403 for anything that could leave the folder (`..` or
/// `.` segments, also percent-encoded, backslashes, absolute or empty
/// segments, drive letters, control characters).
pub fn resolve_path(target: &str) -> std::result::Result<String, u16> {
    let path = target.split(['?', '#']).next().unwrap_or("");
    let Some(rest) = path.strip_prefix('/') else {
        return Err(400); // absolute-form or garbage
    };
    let mut bytes = Vec::with_capacity(rest.len());
    let raw = rest.as_bytes();
    let mut i = 0;
    while i < raw.len() {
        if raw[i] == b'%' {
            let hex = |b: u8| (b as char).to_digit(16);
            match (
                raw.get(i + 1).and_then(|&b| hex(b)),
                raw.get(i + 2).and_then(|&b| hex(b)),
            ) {
                (Some(a), Some(b)) => bytes.push((a * 16 + b) as u8),
                _ => return Err(400),
            }
            i += 3;
        } else {
            bytes.push(raw[i]);
            i += 1;
        }
    }
    let decoded = String::from_utf8(bytes).map_err(|_| 400u16)?;
    if decoded.is_empty() {
        return Ok("index.html".into());
    }
    let (dir, file) = match decoded.strip_suffix('/') {
        Some(d) => (d, "index.html"),
        None => ("", decoded.as_str()),
    };
    let segments: Vec<&str> = if dir.is_empty() {
        file.split('/').collect()
    } else {
        dir.split('/').chain([file]).collect()
    };
    if segments.iter().all(|s| safe_segment(s)) {
        Ok(segments.join("/"))
    } else {
        Err(403)
    }
}

/// Content type by file name.
pub fn content_type(name: &str) -> &'static str {
    let ext = name.rsplit_once('.').map(|(_, e)| e).unwrap_or("");
    match ext.to_ascii_lowercase().as_str() {
        "html" | "htm" => "text/html; charset=utf-8",
        "js" | "mjs" => "text/javascript; charset=utf-8",
        "css" => "text/css; charset=utf-8",
        "json" => "application/json",
        "png" => "image/png",
        "webp" => "image/webp",
        "jpg" | "jpeg" => "image/jpeg",
        "svg" => "image/svg+xml",
        "txt" => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    }
}

/// An HTTP response of the static server.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Response<'a> {
    /// Status code.
    pub status: u16,
    /// `Content-Type`.
    pub content_type: &'static str,
    /// The body (sent for GET, left out for HEAD).
    pub body: &'a [u8],
    /// Whether the request was HEAD.
    pub head_only: bool,
    /// Whether to send `Allow: GET, HEAD` (with 405).
    pub allow: bool,
}

impl Response<'_> {
    fn error(status: u16, message: &'static str) -> Response<'static> {
        Response {
            status,
            content_type: "text/plain; charset=utf-8",
            body: message.as_bytes(),
            head_only: false,
            allow: false,
        }
    }

    /// The status line's reason phrase.
    pub fn reason(&self) -> &'static str {
        match self.status {
            200 => "OK",
            400 => "Bad Request",
            403 => "Forbidden",
            404 => "Not Found",
            405 => "Method Not Allowed",
            408 => "Request Timeout",
            431 => "Request Header Fields Too Large",
            503 => "Service Unavailable",
            505 => "HTTP Version Not Supported",
            _ => "Error",
        }
    }

    /// Status line and headers.
    pub fn head(&self) -> String {
        let mut h = format!(
            "HTTP/1.1 {} {}\r\nContent-Type: {}\r\nContent-Length: {}\r\n\
             Cache-Control: no-cache\r\nX-Content-Type-Options: nosniff\r\n\
             Referrer-Policy: no-referrer\r\nConnection: close\r\n",
            self.status,
            self.reason(),
            self.content_type,
            self.body.len()
        );
        if self.allow {
            h.push_str("Allow: GET, HEAD\r\n");
        }
        h.push_str("\r\n");
        h
    }

    /// Writes the response.
    pub fn write_to(&self, w: &mut dyn Write) -> std::io::Result<()> {
        w.write_all(self.head().as_bytes())?;
        if !self.head_only {
            w.write_all(self.body)?;
        }
        w.flush()
    }
}

/// The time from `now` to `deadline`, `None` once it has come.
fn time_left(deadline: Instant, now: Instant) -> Option<Duration> {
    deadline
        .checked_duration_since(now)
        .filter(|d| !d.is_zero())
}

/// How reading a request head ended.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Outcome {
    /// The head, up to and with its blank line.
    Head(Vec<u8>),
    /// To be answered with this status: 400 (closed mid-head), 408 (too
    /// slow), 431 (too long).
    Failed(u16),
    /// The peer closed (or the connection broke) before sending anything.
    Closed,
}

/// A request head as it arrives.
#[derive(Debug, Default)]
struct HeadBuf {
    buf: Vec<u8>,
}

impl HeadBuf {
    /// Adds bytes: the head once its blank line is in, 431 once it is too
    /// long, else `None` (more to come).
    fn push(&mut self, bytes: &[u8]) -> Option<Outcome> {
        let from = self.buf.len().saturating_sub(3);
        self.buf.extend_from_slice(bytes);
        if let Some(end) = find_end(&self.buf[from..]) {
            let mut head = std::mem::take(&mut self.buf);
            head.truncate(from + end);
            return Some(Outcome::Head(head));
        }
        (self.buf.len() > MAX_REQUEST_HEAD).then_some(Outcome::Failed(431))
    }
}

/// The end of the head: the index after `\r\n\r\n` or `\n\n`.
fn find_end(b: &[u8]) -> Option<usize> {
    (0..b.len()).find_map(|i| {
        if b[i..].starts_with(b"\r\n\r\n") {
            Some(i + 4)
        } else if b[i..].starts_with(b"\n\n") {
            Some(i + 2)
        } else {
            None
        }
    })
}

/// One read towards a head.
enum Step {
    /// Bytes came, not yet the whole head.
    More,
    /// Nothing to read now (would block, timed out, interrupted).
    Stalled,
    Done(Outcome),
}

fn step(r: &mut impl Read, head: &mut HeadBuf) -> Step {
    let mut chunk = [0u8; 4096];
    match r.read(&mut chunk) {
        Ok(0) if head.buf.is_empty() => Step::Done(Outcome::Closed),
        Ok(0) => Step::Done(Outcome::Failed(400)),
        Ok(n) => head.push(&chunk[..n]).map_or(Step::More, Step::Done),
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock
                    | std::io::ErrorKind::TimedOut
                    | std::io::ErrorKind::Interrupted
            ) =>
        {
            Step::Stalled
        }
        Err(_) => Step::Done(Outcome::Closed),
    }
}

/// Reads what a non-blocking connection has for its head: the outcome once
/// there is one, `None` while more is to come.
fn pull(r: &mut impl Read, head: &mut HeadBuf) -> Option<Outcome> {
    loop {
        match step(r, head) {
            Step::More => {}
            Step::Stalled => return None,
            Step::Done(outcome) => return Some(outcome),
        }
    }
}

/// A connection still sending its head.
#[derive(Debug)]
struct Waiting<T> {
    client: IpAddr,
    since: Instant,
    head: HeadBuf,
    conn: T,
}

/// The connections still sending their heads, oldest first, at most `max`
/// of them and `max_per_client` from one address.
#[derive(Debug)]
struct Pending<T> {
    max: usize,
    max_per_client: usize,
    conns: Vec<Waiting<T>>,
}

impl<T: Read> Pending<T> {
    fn new(max: usize, max_per_client: usize) -> Self {
        Pending {
            max,
            max_per_client,
            conns: Vec::new(),
        }
    }

    fn is_empty(&self) -> bool {
        self.conns.is_empty()
    }

    fn waiting_from(&self, client: IpAddr) -> usize {
        self.conns.iter().filter(|w| w.client == client).count()
    }

    /// Adds a connection accepted at `since`; returns the one it pushes out
    /// to stay within the bounds: the oldest of the same address when that
    /// address has its fill, else (all full) the oldest of the address with
    /// the most.
    fn admit(&mut self, client: IpAddr, since: Instant, conn: T) -> Option<T> {
        let out = if self.waiting_from(client) >= self.max_per_client {
            self.conns.iter().position(|w| w.client == client)
        } else if self.conns.len() >= self.max {
            (0..self.conns.len())
                .max_by_key(|&i| (self.waiting_from(self.conns[i].client), Reverse(i)))
        } else {
            None
        };
        let out = out.map(|i| self.conns.remove(i).conn);
        self.conns.push(Waiting {
            client,
            since,
            head: HeadBuf::default(),
            conn,
        });
        out
    }

    /// Reads every connection (without blocking: `T` is non-blocking) and
    /// takes out those done: a head, a failure (408 once `deadline` has
    /// passed since it was accepted), or closed.
    fn sweep(&mut self, now: Instant, deadline: Duration) -> Vec<(T, IpAddr, Outcome)> {
        let mut done = Vec::new();
        let mut kept = Vec::with_capacity(self.conns.len());
        for mut w in self.conns.drain(..) {
            match pull(&mut w.conn, &mut w.head) {
                None if time_left(w.since + deadline, now).is_some() => kept.push(w),
                None => done.push((w.conn, w.client, Outcome::Failed(408))),
                Some(outcome) => done.push((w.conn, w.client, outcome)),
            }
        }
        self.conns = kept;
        done
    }
}

/// The answering slots: at most `max` answers at once, `max_per_client` to
/// one address.
#[derive(Debug)]
struct Slots {
    max: usize,
    max_per_client: usize,
    total: usize,
    per_client: HashMap<IpAddr, usize>,
}

impl Slots {
    fn new(max: usize, max_per_client: usize) -> Self {
        Slots {
            max,
            max_per_client,
            total: 0,
            per_client: HashMap::new(),
        }
    }

    /// Takes a slot for `client`, if one is free.
    fn take(&mut self, client: IpAddr) -> bool {
        let n = self.per_client.get(&client).copied().unwrap_or(0);
        if self.total >= self.max || n >= self.max_per_client {
            return false;
        }
        self.per_client.insert(client, n + 1);
        self.total += 1;
        true
    }

    fn give_back(&mut self, client: IpAddr) {
        if let Some(n) = self.per_client.get_mut(&client)
            && *n > 0
        {
            *n -= 1;
            self.total -= 1;
            if *n == 0 {
                self.per_client.remove(&client);
            }
        }
    }
}

/// Requests read and waiting for an answering slot, oldest first: at most
/// `max` of them, `max_per_client` of one address.
#[derive(Debug)]
struct Queue<T> {
    max: usize,
    max_per_client: usize,
    items: Vec<(IpAddr, Instant, T)>,
}

impl<T> Queue<T> {
    fn new(max: usize, max_per_client: usize) -> Self {
        Queue {
            max,
            max_per_client,
            items: Vec::new(),
        }
    }

    fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Queues `item` of `client`, or gives it back when the queue is full.
    fn push(&mut self, client: IpAddr, now: Instant, item: T) -> std::result::Result<(), T> {
        let mine = self.items.iter().filter(|i| i.0 == client).count();
        if self.items.len() >= self.max || mine >= self.max_per_client {
            return Err(item);
        }
        self.items.push((client, now, item));
        Ok(())
    }

    /// Takes out, in order, the items `slot` finds a slot for (`true`) and
    /// those that have waited `wait` (`false`).
    fn drain(
        &mut self,
        now: Instant,
        wait: Duration,
        mut slot: impl FnMut(IpAddr) -> bool,
    ) -> Vec<(T, IpAddr, bool)> {
        let mut out = Vec::new();
        let mut kept = Vec::with_capacity(self.items.len());
        for (client, since, item) in self.items.drain(..) {
            if slot(client) {
                out.push((item, client, true));
            } else if time_left(since + wait, now).is_none() {
                out.push((item, client, false));
            } else {
                kept.push((client, since, item));
            }
        }
        self.items = kept;
        out
    }
}

/// A taken slot, given back when dropped (also should the answer panic).
struct SlotGuard {
    slots: Arc<Mutex<Slots>>,
    client: IpAddr,
}

impl Drop for SlotGuard {
    fn drop(&mut self) {
        lock(&self.slots).give_back(self.client);
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Writes `bytes`, all of them by `deadline`.
fn write_by(stream: &mut TcpStream, mut bytes: &[u8], deadline: Instant) -> std::io::Result<()> {
    while !bytes.is_empty() {
        let left = time_left(deadline, Instant::now())
            .ok_or_else(|| std::io::Error::from(std::io::ErrorKind::TimedOut))?;
        stream.set_write_timeout(Some(left))?;
        match stream.write(&bytes[..bytes.len().min(1 << 16)]) {
            Ok(0) => return Err(std::io::ErrorKind::WriteZero.into()),
            Ok(n) => bytes = &bytes[n..],
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::Interrupted
                        | std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

impl Response<'_> {
    /// Writes the response on a blocking `stream` within
    /// [`RESPONSE_DEADLINE`] and a second per [`RESPONSE_MIN_RATE`] bytes.
    fn send(&self, stream: &mut TcpStream) -> std::io::Result<()> {
        let body = if self.head_only { &[][..] } else { self.body };
        let deadline = Instant::now()
            + RESPONSE_DEADLINE
            + Duration::from_secs((body.len() / RESPONSE_MIN_RATE) as u64);
        write_by(stream, self.head().as_bytes(), deadline)?;
        write_by(stream, body, deadline)
    }
}

fn failure(status: u16) -> Response<'static> {
    Response::error(
        status,
        match status {
            408 => "the request head did not come in time",
            431 => "the request head is too long",
            503 => "busy",
            _ => "bad request",
        },
    )
}

/// Answers a read head (or its failure) on a blocking stream, then closes.
fn answer(mut stream: TcpStream, site: &Site, head: Outcome) {
    let _ = stream.set_nodelay(true);
    let response = match &head {
        Outcome::Head(head) => site.respond(head),
        Outcome::Failed(status) => failure(*status),
        Outcome::Closed => return,
    };
    let _ = response.send(&mut stream);
    linger_close(stream);
}

/// Sends a short error on a non-blocking connection, as far as it goes at
/// once, and closes it.
fn turn_away(stream: TcpStream, status: u16) {
    let mut s = &stream;
    let _ = failure(status).write_to(&mut s);
    let _ = stream.shutdown(std::net::Shutdown::Write);
}

/// Half-closes and drains what the client still sends (for [`LINGER`] in
/// all), so unread request bytes do not turn the close into a reset that
/// loses the response.
fn linger_close(mut stream: TcpStream) {
    let _ = stream.shutdown(std::net::Shutdown::Write);
    let deadline = Instant::now() + LINGER;
    let mut sink = [0u8; 4096];
    let mut left = 1 << 20;
    while left > 0 {
        let Some(limit) = time_left(deadline, Instant::now()) else {
            break;
        };
        if stream.set_read_timeout(Some(limit)).is_err() {
            break;
        }
        match stream.read(&mut sink) {
            Ok(0) | Err(_) => break,
            Ok(n) => left -= n.min(left),
        }
    }
}

/// Answers a read head on a thread of its own, in the slot taken for
/// `client` (given back when done).
fn hand_off(
    stream: TcpStream,
    client: IpAddr,
    head: Outcome,
    site: &Arc<Site>,
    slots: &Arc<Mutex<Slots>>,
) {
    let guard = SlotGuard {
        slots: slots.clone(),
        client,
    };
    let site = site.clone();
    // If the thread cannot start, the closure is dropped: the guard gives
    // the slot back and the connection closes.
    let _ = std::thread::Builder::new()
        .name("eigenlight-http".into())
        .spawn(move || {
            let _guard = guard;
            if stream.set_nonblocking(false).is_ok() {
                answer(stream, &site, head);
            }
        });
}

/// Serves `site` on `listener` until the process ends, one request per
/// connection.
///
/// # Slow clients cannot lock others out
///
/// A client that sends its request head slowly ("slow loris": a header
/// line every few seconds, on many connections) must not keep others
/// waiting, also when all of them, good and slow, come from 127.0.0.1 so
/// that bounds per address cannot tell them apart. So:
///
/// 1. **Heads are read without a thread each.** The calling thread accepts
///    connections and reads the heads of all of them with non-blocking
///    reads, sweeping them again every 5 ms (at once while there is work),
///    with at most 16 accepts between two sweeps. A connection still
///    sending its head costs a socket and a buffer, never a thread nor an
///    answering slot.
/// 2. **Each head has a total deadline**, [`HEAD_DEADLINE`] from accept,
///    not a time limit per read: a client trickling a header line every
///    second is answered 408 and closed at the deadline all the same.
/// 3. **Waiting heads are bounded, oldest out.** At most
///    [`MAX_PENDING_HEADS_PER_CLIENT`] per client address and
///    [`MAX_PENDING_HEADS`] in all; a new connection beyond that pushes
///    out (503) the oldest waiting one of its own address, or, when all
///    are full, of the address with the most. Since fewer connections are
///    accepted between two sweeps than an address may have waiting, every
///    connection is read at least once before newer ones can push it out.
/// 4. **Answers are bounded per client.** A complete head is answered on a
///    thread of its own, at most [`MAX_CONNECTIONS`] at once and
///    [`MAX_CONNECTIONS_PER_CLIENT`] to one address; beyond that it waits
///    in order for a slot, without holding up anyone else, and is refused
///    with 503 after [`SLOT_WAIT`] or at once when too many wait already.
///    (Refusing at once would break a page load: a browser fetches six
///    files at a time, and several browsers on one machine share the
///    loopback address.) Writing an answer has a total deadline too
///    ([`RESPONSE_DEADLINE`], longer for large files), and so has the
///    linger after it (half a second).
///
/// Hence a slow-loris connection, however many and from wherever, never
/// takes an answering slot and never delays the reading of another
/// connection by more than a sweep: a client that sends its request as it
/// connects has it read within milliseconds of its arrival and answered at
/// once, unless dozens of new connections from its own address arrive
/// before its bytes do. What is left to a hostile client at one's own
/// address is to take its answering slots by reading answers slowly, each
/// for at most its response deadline.
///
/// # Why not an HTTP server crate
///
/// tiny_http (0.12) starts a thread per connection with no bound, sets no
/// read time limit at all (let alone a total one for the head), has no
/// bound per client, and its accept thread stops for good at the first
/// accept error, such as running out of file descriptors to slow
/// connections. hyper has a header timeout but needs the tokio runtime, a
/// large dependency for a viewer on loopback, and leaves bounds per client
/// to its caller all the same. This server answers GET and HEAD of files
/// held in memory, nothing more; [`Site::respond`] does the parsing.
pub fn serve(listener: TcpListener, site: Arc<Site>) -> ! {
    let slots = Arc::new(Mutex::new(Slots::new(
        MAX_CONNECTIONS,
        MAX_CONNECTIONS_PER_CLIENT,
    )));
    let mut waiting: Pending<TcpStream> =
        Pending::new(MAX_PENDING_HEADS, MAX_PENDING_HEADS_PER_CLIENT);
    let mut queue: Queue<(TcpStream, Outcome)> =
        Queue::new(MAX_PENDING_HEADS, MAX_PENDING_HEADS_PER_CLIENT);
    let mut nonblocking = listener.set_nonblocking(false).is_err();
    loop {
        let mut busy = false;
        for _ in 0..ACCEPT_BATCH {
            // Block in accept only with no head or slot to wait for.
            let want = !waiting.is_empty() || !queue.is_empty();
            if want != nonblocking && listener.set_nonblocking(want).is_ok() {
                nonblocking = want;
            }
            match listener.accept() {
                Ok((stream, peer)) => {
                    busy = true;
                    if stream.set_nonblocking(true).is_ok()
                        && let Some(old) = waiting.admit(peer.ip(), Instant::now(), stream)
                    {
                        turn_away(old, 503);
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(_) => {
                    // E.g. out of file descriptors: wait instead of spinning.
                    std::thread::sleep(Duration::from_millis(50));
                    break;
                }
            }
        }
        let now = Instant::now();
        for (stream, client, outcome) in waiting.sweep(now, HEAD_DEADLINE) {
            busy = true;
            match outcome {
                Outcome::Closed => {}
                Outcome::Failed(408) => turn_away(stream, 408),
                head => {
                    if let Err((stream, _)) = queue.push(client, now, (stream, head)) {
                        turn_away(stream, 503);
                    }
                }
            }
        }
        for ((stream, head), client, slot) in
            queue.drain(now, SLOT_WAIT, |client| lock(&slots).take(client))
        {
            busy = true;
            if slot {
                hand_off(stream, client, head, &site, &slots);
            } else {
                turn_away(stream, 503);
            }
        }
        if !busy {
            std::thread::sleep(POLL_INTERVAL);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reads a request head (up to the blank line) from the bytes `r` with
    /// [`step`], as the server's sweep parses heads; 408 once `deadline`
    /// has passed.
    fn read_head(r: &mut &[u8], deadline: Instant) -> Outcome {
        let mut head = HeadBuf::default();
        loop {
            if time_left(deadline, Instant::now()).is_none() {
                return Outcome::Failed(408);
            }
            if let Step::Done(outcome) = step(r, &mut head) {
                return outcome;
            }
        }
    }

    #[test]
    fn paths_resolve_or_are_refused() {
        assert_eq!(resolve_path("/").unwrap(), "index.html");
        assert_eq!(resolve_path("/index.html?x=1#a").unwrap(), "index.html");
        assert_eq!(resolve_path("/model.json").unwrap(), "model.json");
        assert_eq!(resolve_path("/a%20b.txt").unwrap(), "a b.txt");
        assert_eq!(resolve_path("/sub/").unwrap(), "sub/index.html");
        for bad in [
            "/../Cargo.toml",
            "/%2e%2e/Cargo.toml",
            "/%2E%2E/Cargo.toml",
            "/.%2e/x",
            "/a/../../b",
            "/..%2fCargo.toml",
            "/..%5cCargo.toml",
            "/..\\Cargo.toml",
            "//etc/passwd",
            "/%2fetc/passwd",
            "/C:/x",
            "/./index.html",
            "/a%00b",
        ] {
            assert_eq!(resolve_path(bad), Err(403), "{bad}");
        }
        for bad in ["Cargo.toml", "http://x/y", "*", "/%zz", "/%2", "/%ff"] {
            assert_eq!(resolve_path(bad), Err(400), "{bad}");
        }
    }

    #[test]
    fn responses() {
        let mut site = Site::from_files(vec![WebFile {
            name: "index.html".into(),
            bytes: b"<p>hi".to_vec(),
        }]);
        let r = site.respond(b"GET / HTTP/1.1\r\nHost: x\r\n");
        assert_eq!((r.status, r.body), (200, &b"<p>hi"[..]));
        assert!(r.content_type.starts_with("text/html"));
        let r = site.respond(b"HEAD /index.html HTTP/1.0");
        assert!(r.head_only && r.status == 200);
        assert!(r.head().contains("Content-Length: 5\r\n"));
        assert_eq!(site.respond(b"GET /nope HTTP/1.1").status, 404);
        let r = site.respond(b"POST / HTTP/1.1");
        assert!(r.status == 405 && r.head().contains("Allow: GET, HEAD"));
        assert_eq!(site.respond(b"GET /../x HTTP/1.1").status, 403);
        assert_eq!(site.respond(b"\xff\xfe garbage").status, 400);
        assert_eq!(site.respond(b"GET / HTTP/2").status, 505);
        assert_eq!(site.respond(b"").status, 400);
        assert_eq!(site.respond(b"G(T / HTTP/1.1").status, 400);
        site.require_loopback_host(8080);
        assert_eq!(
            site.respond(b"GET / HTTP/1.1\r\nHost: evil.com\r\n").status,
            403
        );
        let ok = site.respond(b"GET / HTTP/1.1\r\nhost: 127.0.0.1:8080\r\n");
        assert_eq!(ok.status, 200);
        // Random bytes never panic.
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..2000 {
            let len = (state % 64) as usize;
            let bytes: Vec<u8> = (0..len)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    let alphabet = b"GET /%.2e\\ HTTP/1.\r\n\xff";
                    alphabet[(state % alphabet.len() as u64) as usize]
                })
                .collect();
            let _ = site.respond(&bytes);
        }
    }

    #[test]
    fn head_reading() {
        let far = Instant::now() + Duration::from_secs(60);
        let mut r: &[u8] = b"GET / HTTP/1.1\r\nA: b\r\n\r\nbody";
        assert_eq!(
            read_head(&mut r, far),
            Outcome::Head(b"GET / HTTP/1.1\r\nA: b\r\n\r\n".to_vec())
        );
        let mut r: &[u8] = b"GET / HTTP/1.0\n\n";
        assert_eq!(
            read_head(&mut r, far),
            Outcome::Head(b"GET / HTTP/1.0\n\n".to_vec())
        );
        let mut r: &[u8] = b"";
        assert_eq!(read_head(&mut r, far), Outcome::Closed);
        let long = vec![b'a'; MAX_REQUEST_HEAD + 10];
        assert_eq!(read_head(&mut &long[..], far), Outcome::Failed(431));
        let mut r: &[u8] = b"GET / HTTP/1.1\r\n";
        assert_eq!(read_head(&mut r, far), Outcome::Failed(400));
        // A deadline already passed reads nothing.
        let mut r: &[u8] = b"GET / HTTP/1.1\r\n\r\n";
        assert_eq!(read_head(&mut r, Instant::now()), Outcome::Failed(408));
    }

    #[test]
    fn time_left_runs_out() {
        let t = Instant::now();
        let s = Duration::from_secs(1);
        assert_eq!(time_left(t + s, t), Some(s));
        assert_eq!(time_left(t, t), None);
        assert_eq!(time_left(t, t + s), None);
    }

    /// A non-blocking reader playing a script: `Some(bytes)` is what one
    /// read gives (empty: closed), `None` (or the end) would block.
    struct Script(std::collections::VecDeque<Option<&'static [u8]>>);

    impl Script {
        fn new(steps: &[Option<&'static [u8]>]) -> Script {
            Script(steps.iter().copied().collect())
        }
    }

    impl Read for Script {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            match self.0.pop_front() {
                Some(Some(b)) => {
                    buf[..b.len()].copy_from_slice(b);
                    Ok(b.len())
                }
                _ => Err(std::io::ErrorKind::WouldBlock.into()),
            }
        }
    }

    #[test]
    fn sweeps_read_heads_and_cut_off_slow_ones_at_the_deadline() {
        let t0 = Instant::now();
        let ip = IpAddr::from([127, 0, 0, 1]);
        let line: Option<&'static [u8]> = Some(b"X-a: b\r\n");
        let mut p = Pending::new(10, 10);
        for conn in [
            // A slow loris: a line at every sweep, never the blank one.
            Script::new(&[
                Some(b"GET / HTTP/1.1\r\n"),
                None,
                line,
                None,
                line,
                None,
                line,
            ]),
            // A client whose request arrives at the second sweep.
            Script::new(&[None, Some(b"GET / HTTP/1.1\r\n"), Some(b"Host: x\r\n\r\n")]),
            Script::new(&[]),                          // silent
            Script::new(&[Some(b"")]),                 // closes at once
            Script::new(&[Some(b"GET /"), Some(b"")]), // closes mid-head
        ] {
            assert!(p.admit(ip, t0, conn).is_none());
        }
        let deadline = Duration::from_secs(10);
        let mut sweep = |after_ms: u64| -> Vec<Outcome> {
            let now = t0 + Duration::from_millis(after_ms);
            p.sweep(now, deadline).into_iter().map(|d| d.2).collect()
        };
        assert_eq!(sweep(1), [Outcome::Closed, Outcome::Failed(400)]);
        assert_eq!(
            sweep(2),
            [Outcome::Head(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n".to_vec())]
        );
        assert_eq!(sweep(9_999), []);
        assert_eq!(sweep(10_000), [Outcome::Failed(408), Outcome::Failed(408)]);
        assert!(p.is_empty());
    }

    #[derive(Debug, PartialEq)]
    struct Tag(u32);

    impl Read for Tag {
        fn read(&mut self, _: &mut [u8]) -> std::io::Result<usize> {
            Err(std::io::ErrorKind::WouldBlock.into())
        }
    }

    #[test]
    fn waiting_heads_are_bounded_oldest_out() {
        let t = Instant::now();
        let [a, b, c] = [[127, 0, 0, 1], [127, 0, 0, 2], [10, 0, 0, 1]].map(IpAddr::from);
        let mut p = Pending::new(4, 2);
        assert_eq!(p.admit(a, t, Tag(1)), None);
        assert_eq!(p.admit(a, t, Tag(2)), None);
        // Its address has its fill: its own oldest goes.
        assert_eq!(p.admit(a, t, Tag(3)), Some(Tag(1)));
        assert_eq!(p.admit(b, t, Tag(4)), None);
        assert_eq!(p.admit(c, t, Tag(5)), None);
        // All full: the oldest of the address with the most goes.
        assert_eq!(p.admit(b, t, Tag(6)), Some(Tag(2)));
        assert_eq!(p.admit(c, t, Tag(7)), Some(Tag(4)));
        let left: Vec<u32> = p.conns.iter().map(|w| w.conn.0).collect();
        assert_eq!(left, [3, 5, 6, 7]);
    }

    #[test]
    fn requests_wait_in_order_for_a_slot() {
        let t = Instant::now();
        let [a, b] = [[127, 0, 0, 1], [10, 0, 0, 1]].map(IpAddr::from);
        let mut q = Queue::new(3, 2);
        assert_eq!(q.push(a, t, 1), Ok(()));
        assert_eq!(q.push(a, t, 2), Ok(()));
        assert_eq!(q.push(a, t, 3), Err(3), "per client");
        assert_eq!(q.push(b, t, 4), Ok(()));
        assert_eq!(q.push(b, t, 5), Err(5), "in all");
        let wait = Duration::from_secs(10);
        // One slot for a: the oldest of a gets it, b waits on.
        let mut free_a = 1;
        let mut slot = |c: IpAddr| {
            let ok = c == a && free_a > 0;
            free_a -= ok as i32;
            ok
        };
        assert_eq!(q.drain(t, wait, &mut slot), [(1, a, true)]);
        assert_eq!(q.drain(t + wait / 2, wait, |_| false), []);
        assert_eq!(q.push(a, t + wait / 2, 6), Ok(()));
        // Past the wait: refused, in order; the later one waits on.
        assert_eq!(
            q.drain(t + wait, wait, |_| false),
            [(2, a, false), (4, b, false)]
        );
        assert_eq!(q.drain(t + wait, wait, |_| true), [(6, a, true)]);
        assert!(q.is_empty());
    }

    #[test]
    fn answering_slots_are_bounded_per_client() {
        let [a, b, c] = [[127, 0, 0, 1], [127, 0, 0, 2], [10, 0, 0, 1]].map(IpAddr::from);
        let mut s = Slots::new(3, 2);
        assert!(s.take(a) && s.take(a));
        assert!(!s.take(a), "per client");
        assert!(s.take(b));
        assert!(!s.take(c), "in all");
        s.give_back(a);
        assert!(s.take(c));
        assert!(!s.take(a));
        s.give_back(IpAddr::from([1, 2, 3, 4])); // not holding one: no-op
        s.give_back(b);
        s.give_back(c);
        assert_eq!((s.total, s.per_client.get(&a)), (1, Some(&1)));
        s.give_back(a);
        assert!(s.per_client.is_empty() && s.total == 0);
    }
}
