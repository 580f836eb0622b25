//! The web viewer end to end: `eigenlight view` serves the exported folder
//! (and nothing else), and the page, rendered by headless Chromium with
//! WebGL2 on SwiftShader, matches `eigenlight relight` pixel for pixel
//! within PSNR 35 dB.
//!
//! The browser tests need Chromium (`apt-get install -y chromium`; CI
//! installs it). Without it they fail with a message saying so; set
//! `EIGENLIGHT_CHROMIUM` to use another Chromium-like binary.

use crate::common;

use common::browser::page_report;

use eigenlight::image::{Encoding, RgbImage};
use eigenlight::input::imageio::read_rgb;
use eigenlight::model::grid::{HemisphereGrid, Projection};
use eigenlight::scene::SceneKind;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

const W: usize = 48;
const H: usize = 36;

/// Small models, made once per test binary: 48×36 spheres lit from the
/// cell centres of the Q = 7 grid, compressed to P = 10: `m.safetensors`
/// (the defaults: major-axis alignment, f16), `m8.safetensors` (plain
/// PCA, 8-bit coefficients), and the same two with a joint colour basis,
/// `mj.safetensors` (aligned, named: auto picks none for joint colour here)
/// and `mj8.safetensors`; coded models (WebP planes): `mw.safetensors`
/// (per-channel, plain PCA), `mwc.safetensors` (joint colour, 3 clusters,
/// plain) and `mwa.safetensors` (per-channel, 2 clusters, aligned).
struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
    model: PathBuf,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        spheres_under_the_q7_cells(&root, W, H);
        let model = root.join("m.safetensors");
        for extra in [
            // The f16 path (coefficients.bin); coded models are `mw*`.
            &["-o", "m.safetensors", "--quantize", "f16"][..],
            &[
                "-o",
                "m8.safetensors",
                "--quantize",
                "u8",
                "--align",
                "none",
            ][..],
            &[
                "-o",
                "mj.safetensors",
                "--color",
                "joint",
                "--align",
                "major-axis",
            ][..],
            &[
                "-o",
                "mj8.safetensors",
                "--color",
                "joint",
                "--quantize",
                "u8",
                "--align",
                "none",
            ][..],
            &[
                "-o",
                "mc8.safetensors",
                "--color",
                "joint",
                "--quantize",
                "u8",
                "--align",
                "major-axis",
                "--clusters",
                "4",
            ][..],
            &[
                "-o",
                "mw.safetensors",
                "--quantize",
                "webp",
                "--align",
                "none",
            ][..],
            &[
                "-o",
                "mwc.safetensors",
                "--color",
                "joint",
                "--quantize",
                "webp",
                "--align",
                "none",
                "--clusters",
                "3",
                // 8-bit bases: the page's u8-rows rotated components.
                "--basis-bits",
                "8",
            ][..],
            &[
                "-o",
                "mwa.safetensors",
                "--quantize",
                "webp",
                "--plane-quality",
                "70",
                "--align",
                "major-axis",
                "--clusters",
                "2",
            ][..],
        ] {
            let out = eigenlight_cmd(&root)
                .args(["compress", "data", "--grid", "7", "-p", "10"])
                .args(extra)
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "compress {extra:?} failed: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        Fixture {
            _dir: dir,
            root,
            model,
        }
    })
}

/// `root/data`: the spheres at `w` × `h`, lit from the cell centres of the
/// Q = 7 grid.
fn spheres_under_the_q7_cells(root: &Path, w: usize, h: usize) {
    let data = root.join("data");
    std::fs::create_dir(&data).unwrap();
    let lights: Vec<[f64; 3]> = HemisphereGrid::new(7, Projection::Equidistant)
        .unwrap()
        .cells()
        .iter()
        .map(|c| c.direction)
        .collect();
    common::render_dataset(&data, SceneKind::Spheres, w, h, &lights);
}

fn eigenlight_cmd(dir: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_eigenlight"));
    c.current_dir(dir)
        .arg("--quiet")
        .env_remove("RUST_BACKTRACE");
    c
}

/// A running `eigenlight view`, stopped when dropped.
struct Server {
    child: Child,
    url: String,
    addr: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_view(model: &str) -> Server {
    start_view_at(&fixture().root, model)
}

/// `eigenlight view` of model `model` in folder `root`.
fn start_view_at(root: &Path, model: &str) -> Server {
    let mut child = eigenlight_cmd(root)
        .args(["view", model, "--port", "0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cannot start eigenlight view");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let url = line.trim().to_string();
    if !url.starts_with("http://127.0.0.1:") {
        let _ = child.kill();
        let mut err = String::new();
        let _ = child.stderr.take().unwrap().read_to_string(&mut err);
        panic!("view printed {url:?}, not a loopback URL; stderr: {err}");
    }
    let addr = url
        .trim_start_matches("http://")
        .trim_end_matches('/')
        .to_string();
    Server { child, url, addr }
}

/// Sends raw bytes, returns the raw answer (empty if the server just closed).
fn raw(addr: &str, request: &[u8]) -> Vec<u8> {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let _ = s.write_all(request);
    let _ = s.shutdown(std::net::Shutdown::Write);
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    out
}

/// Status code and the answer as text.
fn get(addr: &str, request: &str) -> (u16, String) {
    let answer = String::from_utf8_lossy(&raw(addr, request.as_bytes())).into_owned();
    let status = answer
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no status line in {answer:?} for {request:?}"));
    (status, answer)
}

fn header<'a>(answer: &'a str, name: &str) -> Option<&'a str> {
    let head = answer.split("\r\n\r\n").next()?;
    head.lines().find_map(|l| {
        let (n, v) = l.split_once(':')?;
        n.eq_ignore_ascii_case(name).then(|| v.trim())
    })
}

#[test]
fn server_serves_only_the_export() {
    let s = start_view("m.safetensors");
    let host = format!("Host: {}\r\n", s.addr);
    let req = |line: &str| format!("{line}\r\n{host}\r\n");

    let (status, answer) = get(&s.addr, &req("GET / HTTP/1.1"));
    assert_eq!(status, 200, "{answer}");
    assert!(
        header(&answer, "content-type")
            .unwrap()
            .starts_with("text/html")
    );
    assert!(answer.contains("<canvas"));
    for (path, ty) in [
        ("/index.html", "text/html"),
        ("/viewer.js", "text/javascript"),
        ("/style.css", "text/css"),
        ("/model.json", "application/json"),
        ("/rotated.bin", "application/octet-stream"),
        ("/coefficients.bin?x=1", "application/octet-stream"),
    ] {
        let (status, answer) = get(&s.addr, &req(&format!("GET {path} HTTP/1.1")));
        assert_eq!(status, 200, "{path}");
        assert!(
            header(&answer, "content-type").unwrap().starts_with(ty),
            "{path}"
        );
    }
    // HEAD: headers only.
    let (status, answer) = get(&s.addr, &req("HEAD /model.json HTTP/1.1"));
    assert_eq!(status, 200);
    let len: usize = header(&answer, "content-length").unwrap().parse().unwrap();
    assert!(len > 100 && answer.ends_with("\r\n\r\n"), "{answer}");

    // Nothing outside the folder, however it is spelled.
    for path in [
        "/../Cargo.toml",
        "/%2e%2e/Cargo.toml",
        "/%2E%2E/m.safetensors",
        "/..%2fm.safetensors",
        "/%2e%2e%5cm.safetensors",
        "/..\\m.safetensors",
        "/a/../../m.safetensors",
        "//etc/passwd",
        "/%2fetc/passwd",
        "/./index.html",
        "/C:/Windows/win.ini",
        "/data/lights.lp",
        "/m.safetensors",
        "/%00",
        "http://evil.example/../m.safetensors",
    ] {
        let (status, answer) = get(&s.addr, &req(&format!("GET {path} HTTP/1.1")));
        assert!(
            [400, 403, 404].contains(&status),
            "{path}: status {status}\n{answer}"
        );
        assert!(
            !answer.contains("[package]") && !answer.contains("root:"),
            "{path}"
        );
    }
    let (status, _) = get(&s.addr, &req("GET /missing.png HTTP/1.1"));
    assert_eq!(status, 404);
    // Other methods.
    for method in ["POST", "PUT", "DELETE", "OPTIONS", "PATCH"] {
        let r = format!("{method} /index.html HTTP/1.1\r\n{host}Content-Length: 5\r\n\r\nhello");
        let (status, answer) = get(&s.addr, &r);
        assert_eq!(status, 405, "{method}");
        assert_eq!(header(&answer, "allow"), Some("GET, HEAD"));
    }
    // A foreign Host (DNS rebinding) is refused.
    let (status, _) = get(&s.addr, "GET / HTTP/1.1\r\nHost: evil.example\r\n\r\n");
    assert_eq!(status, 403);

    // Garbage of every kind, then the server still answers.
    let mut junk: Vec<Vec<u8>> = vec![
        b"\r\n\r\n".to_vec(),
        b"GET\r\n\r\n".to_vec(),
        b"GET / HTTP/9.9\r\n\r\n".to_vec(),
        b"GET /%zz HTTP/1.1\r\n\r\n".to_vec(),
        vec![0xff; 1000],
        vec![b'A'; 100_000],
        b"GET / HTTP/1.1\r\nHost: x".to_vec(), // closed mid-head
        Vec::new(),
    ];
    let mut state = 0x2545_f491_4f6c_dd1du64;
    for _ in 0..20 {
        let len = (state % 300) as usize;
        junk.push(
            (0..len)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    state as u8
                })
                .collect(),
        );
    }
    for j in &junk {
        let answer = raw(&s.addr, j);
        if let Some(status) = String::from_utf8_lossy(&answer).split(' ').nth(1) {
            assert!(!status.starts_with('2'), "junk got {status}");
        }
    }
    let (status, _) = get(&s.addr, &req("GET /index.html HTTP/1.0"));
    assert_eq!(status, 200, "the server stopped answering after garbage");
}

/// Slow-loris clients do not lock others out: 70 connections from
/// loopback (more than the server answers at once), each sending
/// `GET / HTTP/1.1` and then a header line every 1.5 s, never the blank line
/// that ends the head, each reconnecting at once when the server drops it.
/// Meanwhile a normal request from another connection is answered 200
/// within 3 s, again and again.
#[test]
fn slow_clients_do_not_lock_out_others() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    const SLOW: usize = 70;
    let s = start_view("m.safetensors");
    let addr: std::net::SocketAddr = s.addr.parse().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let lorises = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let started = Instant::now();
            let connect = || {
                let mut c = TcpStream::connect_timeout(&addr, Duration::from_secs(1)).ok()?;
                c.write_all(b"GET / HTTP/1.1\r\n").ok()?;
                c.set_nonblocking(true).ok()?;
                Some(c)
            };
            // Still waiting on its head: nothing to read, not closed.
            let open = |c: &mut TcpStream| {
                matches!(c.read(&mut [0u8; 512]),
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock)
            };
            let mut conns: Vec<Option<TcpStream>> = (0..SLOW).map(|_| connect()).collect();
            let mut opened = SLOW;
            // Bounded: 20 s, 3000 connections.
            while !stop.load(Ordering::Relaxed) && started.elapsed() < Duration::from_secs(20) {
                for _ in 0..15 {
                    std::thread::sleep(Duration::from_millis(100));
                    if stop.load(Ordering::Relaxed) {
                        break;
                    }
                }
                for c in conns.iter_mut() {
                    let alive = c
                        .as_mut()
                        .is_some_and(|c| open(c) && c.write_all(b"X-a: b\r\n").is_ok());
                    if !alive && opened < 3000 {
                        *c = connect();
                        opened += 1;
                    }
                }
            }
            opened
        })
    };
    // Let the slow ones settle in.
    std::thread::sleep(Duration::from_secs(2));
    let request = format!("GET / HTTP/1.1\r\nHost: {}\r\n\r\n", s.addr);
    let mut answers = Vec::new();
    for round in 0..3 {
        if round > 0 {
            std::thread::sleep(Duration::from_secs(3));
        }
        let t = Instant::now();
        let answer = String::from_utf8_lossy(&raw(&s.addr, request.as_bytes())).into_owned();
        let took = t.elapsed();
        eprintln!(
            "with {SLOW} slow clients, GET / answered in {took:?}: {:?}",
            answer.lines().next().unwrap_or("(nothing)")
        );
        answers.push((took, answer));
    }
    stop.store(true, Ordering::Relaxed);
    let opened = lorises.join().unwrap();
    eprintln!("the slow clients opened {opened} connections");
    for (took, answer) in &answers {
        assert!(
            answer.starts_with("HTTP/1.1 200 ") && answer.contains("<canvas"),
            "a normal request was not served while slow clients went on (after {took:?}): {:?}",
            answer
                .lines()
                .next()
                .unwrap_or("(nothing: reset or closed)")
        );
        assert!(
            *took < Duration::from_secs(3),
            "a normal request waited {took:?} on slow clients"
        );
    }
}

/// The page's self test result (`?selftest=…`), as it reported it; a
/// failure if it reported an error instead.
fn selftest_report(url: &str) -> String {
    let r = page_report(url, &[]);
    assert_eq!(r.kind, "selftest", "{url}: the page reported {r:?}");
    r.text
}

/// The page's first frame in test mode (`?test=1`), as the canvas holds it,
/// cropped to the image; a failure naming the page's error if it had one.
fn page_frame(url: &str) -> RgbImage {
    page_frame_sized(url, W, H)
}

/// [`page_frame`] of a `width` × `height` canvas.
fn page_frame_sized(url: &str, width: usize, height: usize) -> RgbImage {
    let r = page_report(
        url,
        &[format!(
            "--window-size={},{}",
            width.max(320),
            height.max(240)
        )],
    );
    assert_eq!(r.kind, "frame", "{url}: the page reported {r:?}");
    let mut parts = r.text.split(' ');
    let mut size = || -> usize { parts.next().unwrap().parse().unwrap() };
    let (w, h) = (size(), size());
    let hex = parts.next().unwrap();
    assert!(
        w >= width && h >= height && hex.len() == w * h * 6,
        "{url}: a {w}×{h} frame"
    );
    let byte = |i: usize| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).unwrap();
    let mut out = RgbImage::new(width, height);
    for y in 0..height {
        for x in 0..width * 3 {
            out.pixels[y * width * 3 + x] = byte(y * w * 3 + x) as f32 / 255.0;
        }
    }
    out
}

/// `eigenlight relight` of a fixture model with `args`, as display values.
fn cli_relight(model: &str, args: &[&str], dir: &Path, name: &str) -> RgbImage {
    cli_relight_at(&fixture().root, model, args, dir, name)
}

/// [`cli_relight`] of model `model` in folder `root`.
fn cli_relight_at(root: &Path, model: &str, args: &[&str], dir: &Path, name: &str) -> RgbImage {
    let out = dir.join(format!("{name}_cli.png"));
    let run = eigenlight_cmd(root)
        .args(["relight", model])
        .args(args)
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "relight {args:?}: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    read_rgb(&out, Encoding::Linear).unwrap()
}

/// Screenshots the page for each (query, CLI arguments, PSNR floor) and
/// compares it with `eigenlight relight` of the same model.
fn compare_with_cli(model: &str, cases: &[(String, Vec<String>, f64)]) {
    let s = start_view(model);
    let dir = tempfile::tempdir().unwrap();
    // One Chromium per case, all at once (each mostly waits on start-up).
    std::thread::scope(|scope| {
        let runs: Vec<_> = cases
            .iter()
            .enumerate()
            .map(|(i, (query, args, floor))| {
                let (s, dir) = (&s, dir.path());
                scope.spawn(move || {
                    let url = format!("{}index.html?{query}&test=1", s.url);
                    let name = format!("case{i}");
                    let page = page_frame(&url);
                    let args: Vec<&str> = args.iter().map(String::as_str).collect();
                    let want = cli_relight(model, &args, dir, &name);
                    let psnr = eigenlight::metrics::psnr(&want.pixels, &page.pixels);
                    eprintln!("browser vs CLI, {model} ?{query}: PSNR {psnr:.2} dB");
                    assert!(
                        psnr >= *floor,
                        "{model} ?{query}: the page differs from `eigenlight relight \
                         {model} {}`: PSNR {psnr:.2} dB < {floor} dB",
                        args.join(" "),
                    );
                })
            })
            .collect();
        for r in runs {
            if let Err(e) = r.join() {
                std::panic::resume_unwind(e);
            }
        }
    });
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

#[test]
fn browser_matches_cli_relight() {
    let f = fixture();
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(exported_json(&f.model)).unwrap()).unwrap();
    let sky_ev = |name: &str| -> String {
        let s = json["skies"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["name"] == name)
            .unwrap();
        format!("{:.1}", s["exposure_ev"].as_f64().unwrap())
    };
    let noon = sky_ev("noon");
    let sunset = sky_ev("sunset");
    let light = "light=0.3,-0.4,0.8&exposure=0&k=10".to_string();
    let light_args = strings(&["--light", "0.3,-0.4,0.8", "--exposure", "0"]);
    compare_with_cli(
        "m.safetensors",
        &[
            (light.clone(), light_args.clone(), 35.0),
            (
                "light=-0.5,0.2,0.6&exposure=1&k=4&intensity=0.7".into(),
                strings(&[
                    "--light",
                    "-0.5,0.2,0.6",
                    "--light-color",
                    "0.7",
                    "--exposure",
                    "1",
                    "-k",
                    "4",
                ]),
                35.0,
            ),
            (
                format!("sky=noon&exposure={noon}"),
                strings(&[
                    "--sky",
                    "--sun-elevation",
                    "62",
                    "--sun-azimuth",
                    "180",
                    "--exposure",
                    &noon,
                ]),
                35.0,
            ),
            // A turned environment: the sun exactly, the sky resampled
            // cell by cell (an approximation).
            (
                format!("sky=sunset&rotate=40&exposure={sunset}"),
                strings(&[
                    "--sky",
                    "--sun-elevation",
                    "3",
                    "--sun-azimuth",
                    "265",
                    "--env-rotate",
                    "40",
                    "--exposure",
                    &sunset,
                ]),
                30.0,
            ),
        ],
    );
    // 8-bit coefficients (scale and offset folded into χ), plain PCA.
    compare_with_cli(
        "m8.safetensors",
        &[
            (light, light_args, 35.0),
            (
                "light=0.1,0.6,0.5&exposure=0.5&k=3".into(),
                strings(&["--light", "0.1,0.6,0.5", "--exposure", "0.5", "-k", "3"]),
                35.0,
            ),
        ],
    );
}

/// The `model.json` a running `eigenlight view` serves.
fn served_json(s: &Server) -> serde_json::Value {
    let (status, answer) = get(
        &s.addr,
        &format!("GET /model.json HTTP/1.1\r\nHost: {}\r\n\r\n", s.addr),
    );
    assert_eq!(status, 200, "{answer}");
    let body = answer.split_once("\r\n\r\n").unwrap().1;
    serde_json::from_str(body).unwrap()
}

/// Joint colour models (coloured eigencomponents, one coefficient set a
/// pixel, G texture layers) render as `eigenlight relight` renders them,
/// under white lights and a coloured sky, f16 and 8-bit.
#[test]
fn browser_matches_cli_relight_for_joint_colour() {
    let json = {
        let s = start_view("mj.safetensors");
        served_json(&s)
    };
    assert_eq!(json["color_basis"], "joint");
    let n = json["cells"].as_u64().unwrap();
    let slots = json["bins_used"].as_array().unwrap().len() as u64;
    assert!(slots > 1, "the joint fixture should be aligned");
    assert_eq!(
        json["files"]["rotated"]["shape"],
        serde_json::json!([slots, 11, 3, n])
    );
    assert_eq!(
        json["files"]["coefficients"]["shape"],
        serde_json::json!([3, H, W, 4])
    );
    let noon = json["skies"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "noon")
        .unwrap()["exposure_ev"]
        .as_f64()
        .unwrap();
    let noon = format!("{noon:.1}");
    let light = "light=0.3,-0.4,0.8&exposure=0&k=10".to_string();
    let light_args = strings(&["--light", "0.3,-0.4,0.8", "--exposure", "0"]);
    compare_with_cli(
        "mj.safetensors",
        &[
            (light.clone(), light_args.clone(), 35.0),
            (
                "light=-0.5,0.2,0.6&exposure=1&k=4&intensity=0.7".into(),
                strings(&[
                    "--light",
                    "-0.5,0.2,0.6",
                    "--light-color",
                    "0.7",
                    "--exposure",
                    "1",
                    "-k",
                    "4",
                ]),
                35.0,
            ),
            (
                format!("sky=noon&exposure={noon}"),
                strings(&[
                    "--sky",
                    "--sun-elevation",
                    "62",
                    "--sun-azimuth",
                    "180",
                    "--exposure",
                    &noon,
                ]),
                35.0,
            ),
        ],
    );
    compare_with_cli(
        "mj8.safetensors",
        &[
            (light, light_args, 35.0),
            (
                "light=0.1,0.6,0.5&exposure=0.5&k=3".into(),
                strings(&["--light", "0.1,0.6,0.5", "--exposure", "0.5", "-k", "3"]),
                35.0,
            ),
        ],
    );
}

/// A clustered model (4 clusters, joint colour, aligned, 8-bit) in the page
/// relights as the CLI does: its slots are (cluster, bin) pairs.
#[test]
fn browser_matches_cli_relight_for_clustered_models() {
    let json = {
        let s = start_view("mc8.safetensors");
        served_json(&s)
    };
    assert_eq!(json["clusters"], 4);
    let slots = json["bins_used"].as_array().unwrap().len();
    assert_eq!(json["angle_bins"], slots);
    compare_with_cli(
        "mc8.safetensors",
        &[
            (
                "light=0.3,-0.4,0.8&exposure=0&k=10".into(),
                strings(&["--light", "0.3,-0.4,0.8", "--exposure", "0"]),
                35.0,
            ),
            (
                "light=-0.5,0.2,0.6&exposure=1&k=4".into(),
                strings(&["--light", "-0.5,0.2,0.6", "--exposure", "1", "-k", "4"]),
                35.0,
            ),
        ],
    );
}

/// The exported model.json of the fixture (written once by export-web).
fn exported_json(model: &Path) -> PathBuf {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| {
        let out = model.parent().unwrap().join("export");
        let run = eigenlight_cmd(model.parent().unwrap())
            .args(["export-web", "m.safetensors", "-o", "export"])
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "export-web: {}",
            String::from_utf8_lossy(&run.stderr)
        );
        out.join("model.json")
    })
    .clone()
}

#[test]
fn export_web_writes_a_static_folder() {
    let f = fixture();
    let json_path = exported_json(&f.model);
    let dir = json_path.parent().unwrap();
    for name in [
        "index.html",
        "viewer.js",
        "style.css",
        "model.json",
        "rotated.bin",
        "coefficients.bin",
        "bins.bin",
    ] {
        assert!(dir.join(name).is_file(), "{name} missing");
    }
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&json_path).unwrap()).unwrap();
    assert_eq!(j["width"], W);
    assert_eq!(j["height"], H);
    assert_eq!(j["components"], 10);
    assert_eq!(j["q"], 7);
    assert_eq!(
        j["cells"].as_u64().unwrap() as usize,
        j["grid"]["rows"].as_array().unwrap().len()
    );
    let html = std::fs::read_to_string(dir.join("index.html")).unwrap();
    assert!(
        !html.contains("http://") && !html.contains("https://"),
        "the page must not load anything from elsewhere"
    );
    // An output path that is a file is an error naming it.
    std::fs::write(f.root.join("afile"), b"x").unwrap();
    let run = eigenlight_cmd(&f.root)
        .args(["export-web", "m.safetensors", "-o", "afile"])
        .output()
        .unwrap();
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("afile"));
}

/// Directions to test the page's interpolation with: cell centres, points
/// between them, the pole, the rim, below the horizon, unnormalised.
fn test_directions() -> Vec<[f64; 3]> {
    let mut dirs: Vec<[f64; 3]> = vec![
        [0.0, 0.0, 1.0],
        [0.0, 0.0, 3.0],
        [1.0, 0.0, 0.0],
        [0.0, -1.0, 0.0],
        [0.6, 0.8, 0.0],
        [0.3, -0.4, 0.8],
        [0.999, 0.01, 0.0447],
        [-0.6, 0.6, 0.01],
        [0.2, 0.1, -0.3],
        [1e-17, 0.0, 1.0],
    ];
    for c in HemisphereGrid::new(7, Projection::Equidistant)
        .unwrap()
        .cells()
        .iter()
        .step_by(3)
    {
        dirs.push(c.direction);
    }
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    for _ in 0..70 {
        let z = next();
        let phi = next() * std::f64::consts::TAU;
        let r = (1.0 - z * z).sqrt();
        dirs.push([r * phi.cos(), r * phi.sin(), z]);
    }
    dirs
}

#[test]
fn browser_interpolation_matches_the_grid() {
    let s = start_view("m.safetensors");
    let dirs = test_directions();
    let list: Vec<String> = dirs
        .iter()
        .map(|d| format!("{:e},{:e},{:e}", d[0], d[1], d[2]))
        .collect();
    let grids = [
        ("model", 7, Projection::Equidistant),
        ("21,equal-area", 21, Projection::EqualArea),
        ("21,equidistant", 21, Projection::Equidistant),
        ("4,equidistant", 4, Projection::Equidistant),
    ];
    let spec: Vec<&str> = grids.iter().map(|g| g.0).collect();
    let url = format!(
        "{}index.html?selftest=interp&grid={}&dirs={}",
        s.url,
        spec.join("%7C"),
        list.join(";")
    );
    let text = selftest_report(&url);
    let got: serde_json::Value = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("the page's self test gave {text:?} ({e})"));
    let got = got.as_array().unwrap();
    assert_eq!(got.len(), grids.len());
    for ((label, q, projection), page) in grids.iter().zip(got) {
        let grid = HemisphereGrid::new(*q, *projection).unwrap();
        assert_eq!(
            page["cells"].as_u64().unwrap() as usize,
            grid.len(),
            "{label}"
        );
        let weights = page["weights"].as_array().unwrap();
        assert_eq!(weights.len(), dirs.len());
        for (d, w) in dirs.iter().zip(weights) {
            let want = grid.interpolate(*d);
            let w: Vec<(usize, f64)> = w
                .as_array()
                .unwrap()
                .iter()
                .map(|p| (p[0].as_u64().unwrap() as usize, p[1].as_f64().unwrap()))
                .collect();
            assert_eq!(
                w.len(),
                want.len(),
                "{label} {d:?}: page {w:?}, grid {want:?}"
            );
            for ((c, x), (cw, xw)) in w.iter().zip(&want) {
                assert_eq!(c, cw, "{label} {d:?}: page {w:?}, grid {want:?}");
                assert!(
                    (x - xw).abs() < 1e-9,
                    "{label} {d:?}: page {w:?}, grid {want:?}"
                );
            }
        }
    }
}

/// The fixture model `name` as the library reads it.
fn fixture_model(name: &str) -> eigenlight::model::Model {
    eigenlight::model::load_model(&fixture().root.join(name)).unwrap()
}

/// FNV-1a (32-bit), as the page's `?selftest=codes` computes it.
fn fnv1a(bytes: impl IntoIterator<Item = u8>) -> u32 {
    bytes.into_iter().fold(0x811c_9dc5u32, |h, b| {
        (h ^ b as u32).wrapping_mul(0x0100_0193)
    })
}

/// A coded model's codes laid out as the page's 8-bit layers
/// (`[sets·G][H][W][4]`, layer s·G + ⌊k/4⌋, channel k mod 4).
fn code_layers(model: &eigenlight::model::Model) -> Vec<u8> {
    let eigenlight::model::Coefficients::U8 { codes, .. } = &model.coefficients else {
        panic!("a coded model has 8-bit codes");
    };
    let p = model.info.components;
    let sets = model.info.color.sets();
    let g = p.div_ceil(4);
    let px = model.info.width * model.info.height;
    let mut out = vec![0u8; sets * g * px * 4];
    for i in 0..px {
        for s in 0..sets {
            for k in 0..p {
                out[((s * g + k / 4) * px + i) * 4 + k % 4] = codes[(i * sets + s) * p + k];
            }
        }
    }
    out
}

/// A coded model's export ships the model's own WebP images (no
/// `coefficients.bin`), and the page, decoding them in the browser, holds
/// exactly the CLI's codes and slots: colour management is off and its red
/// to code table is the inverse of `plane_coding::luma_to_rgb`.
#[test]
fn browser_decodes_coded_planes_to_the_cli_codes() {
    for name in ["mw.safetensors", "mwc.safetensors", "mwa.safetensors"] {
        let model = fixture_model(name);
        assert!(model.coded.is_some(), "{name} is coded");
        let s = start_view(name);
        let json = served_json(&s);
        assert_eq!(json["quantization"], "webp");
        let c = &json["files"]["coefficients"];
        assert_eq!(c["dtype"], "webp");
        let images = c["images"].as_array().unwrap();
        assert_eq!(images.len(), model.coded.as_ref().unwrap().images.len());
        for (img, want) in images.iter().zip(&model.coded.as_ref().unwrap().images) {
            let path = img.as_str().unwrap();
            assert_serves_the_image(&s, path, want);
        }
        let (status, _) = get(
            &s.addr,
            &format!("GET /coefficients.bin HTTP/1.1\r\nHost: {}\r\n\r\n", s.addr),
        );
        assert_eq!(
            status, 404,
            "{name}: a coded export has no coefficients.bin"
        );
        assert_page_holds_the_cli_codes(&s, &model, name);
    }
}

/// The image at `path` of server `s` is `want`, byte for byte, as WebP.
fn assert_serves_the_image(s: &Server, path: &str, want: &[u8]) {
    let answer = raw(
        &s.addr,
        format!("GET /{path} HTTP/1.1\r\nHost: {}\r\n\r\n", s.addr).as_bytes(),
    );
    let at = answer.windows(4).position(|w| w == b"\r\n\r\n").unwrap() + 4;
    let head = String::from_utf8_lossy(&answer[..at]).into_owned();
    assert!(head.starts_with("HTTP/1.1 200"), "{path}: {head}");
    assert_eq!(header(&head, "content-type"), Some("image/webp"), "{path}");
    assert_eq!(&answer[at..], want, "{path} is not the model's image");
}

/// The page served by `s` (`?selftest=codes`) holds exactly the CLI's
/// codes and slots of `model` (for a pyramid, its level 0), through the
/// inverse of `plane_coding::luma_to_rgb`.
fn assert_page_holds_the_cli_codes(s: &Server, model: &eigenlight::model::Model, name: &str) {
    use eigenlight::model::plane_coding::luma_to_rgb;
    let text = selftest_report(&format!("{}index.html?selftest=codes", s.url));
    let got: serde_json::Value = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("{name}: the page's self test gave {text:?} ({e})"));
    let table: Vec<u64> = (0..=255u8).map(|y| luma_to_rgb(y) as u64).collect();
    assert_eq!(got["luma_to_red"], serde_json::json!(table), "{name}");
    let layers = code_layers(model);
    assert_eq!(got["length"], layers.len(), "{name}");
    assert_eq!(
        got["codes"],
        fnv1a(layers),
        "{name}: the page's decoded codes are not the CLI's"
    );
    let rot = eigenlight::synthesis::rotated::RotatedComponents::new(model).unwrap();
    assert_eq!(
        got["slots"],
        fnv1a(rot.pixel_slot.iter().flat_map(|v| v.to_le_bytes())),
        "{name}: the page's slots are not the CLI's"
    );
}

/// Coded models relight in the page as `eigenlight relight` relights them:
/// per-channel and joint colour, clustered (scale and offset per cluster,
/// folded into each slot's χ) and aligned.
#[test]
fn browser_matches_cli_relight_for_coded_models() {
    let light = "light=0.3,-0.4,0.8&exposure=0&k=10".to_string();
    let light_args = strings(&["--light", "0.3,-0.4,0.8", "--exposure", "0"]);
    let dim = (
        "light=-0.5,0.2,0.6&exposure=1&k=4&intensity=0.7".to_string(),
        strings(&[
            "--light",
            "-0.5,0.2,0.6",
            "--light-color",
            "0.7",
            "--exposure",
            "1",
            "-k",
            "4",
        ]),
        35.0,
    );
    for name in ["mw.safetensors", "mwc.safetensors", "mwa.safetensors"] {
        compare_with_cli(
            name,
            &[(light.clone(), light_args.clone(), 35.0), dim.clone()],
        );
    }
    let json = {
        let s = start_view("mwc.safetensors");
        served_json(&s)
    };
    let noon = json["skies"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "noon")
        .unwrap()["exposure_ev"]
        .as_f64()
        .unwrap();
    let noon = format!("{noon:.1}");
    compare_with_cli(
        "mwc.safetensors",
        &[(
            format!("sky=noon&exposure={noon}"),
            strings(&[
                "--sky",
                "--sun-elevation",
                "62",
                "--sun-azimuth",
                "180",
                "--exposure",
                &noon,
            ]),
            35.0,
        )],
    );
}

/// The bytes a browser downloads for a coded model's export, counted: every
/// file of the folder but the page (index.html, viewer.js, style.css) and
/// model.json's sky light maps (`skies`, the same for every model). For the
/// unaligned fixture models they are at most 1.1× the model file. (An aligned
/// model's rotated components, one set per angle bin in use, come on top.)
#[test]
fn coded_export_downloads_about_the_model_file() {
    let f = fixture();
    for name in ["mw.safetensors", "mwc.safetensors"] {
        let out = tempfile::tempdir().unwrap();
        let dir = out.path().join("site");
        let run = eigenlight_cmd(&f.root)
            .args(["export-web", name, "-o"])
            .arg(&dir)
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "export-web {name}: {}",
            String::from_utf8_lossy(&run.stderr)
        );
        assert!(!dir.join("coefficients.bin").exists(), "{name}");
        let mut total = 0u64;
        let mut stack = vec![dir.clone()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let e = e.unwrap();
                let path = e.path();
                if path.is_dir() {
                    stack.push(path);
                    continue;
                }
                let file = e.file_name().to_string_lossy().into_owned();
                if d == dir && ["index.html", "viewer.js", "style.css"].contains(&file.as_str()) {
                    continue;
                }
                total += e.metadata().unwrap().len();
            }
        }
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("model.json")).unwrap()).unwrap();
        let skies = serde_json::to_vec(&json["skies"]).unwrap().len() as u64;
        let counted = total - skies;
        let model_bytes = std::fs::metadata(f.root.join(name)).unwrap().len();
        let ratio = counted as f64 / model_bytes as f64;
        eprintln!(
            "{name}: export {total} bytes, {counted} without the sky maps; model file \
             {model_bytes} bytes: {ratio:.3}×"
        );
        assert!(
            ratio <= 1.1,
            "{name}: the export's download is {ratio:.3}× the model file"
        );
    }
}

/// Width and height of the tiled fixture: wider than
/// `plane_coding::TILED_SIDE`, so its planes are coded in 512-px tiles.
const TW: usize = 2100;
const TH: usize = 40;

/// A model whose planes are tiled (`mt.safetensors`: 2100×40 spheres, joint
/// colour, aligned, 2 clusters, coded), in a folder of its own.
fn tiled_fixture() -> &'static Path {
    static F: OnceLock<tempfile::TempDir> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        spheres_under_the_q7_cells(dir.path(), TW, TH);
        let out = eigenlight_cmd(dir.path())
            .args([
                "compress",
                "data",
                "--grid",
                "7",
                "-p",
                "10",
                "-o",
                "mt.safetensors",
            ])
            .args([
                "--color",
                "joint",
                "--align",
                "major-axis",
                "--clusters",
                "2",
            ])
            .args(["--quantize", "webp"])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "compress of the tiled fixture failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        dir
    })
    .path()
}

/// A model with tiled planes goes to the page as a tile pyramid: level 0
/// is the model's own images (the page holds the CLI's codes and slots,
/// and relights as `eigenlight relight` does), and a coarse level, shown
/// at its zoom, is the CLI's picture averaged over its blocks.
#[test]
fn browser_relights_a_tile_pyramid() {
    let root = tiled_fixture();
    let model = eigenlight::model::load_model(&root.join("mt.safetensors")).unwrap();
    let coded = model.coded.as_ref().expect("coded");
    assert_eq!(coded.tile, eigenlight::model::plane_coding::PYRAMID_TILE);
    let s = start_view_at(root, "mt.safetensors");
    let json = served_json(&s);
    let c = &json["files"]["coefficients"];
    assert_eq!(c["dtype"], "webp-pyramid");
    assert_eq!(
        c["levels"],
        serde_json::json!([[2100, 40], [1050, 20], [525, 10], [263, 5]])
    );
    // Level 0 is the model's images, byte for byte.
    let parts = eigenlight::model::plane_coding::tiles(TW, TH, coded.tile);
    for (j, want) in coded.images.iter().enumerate() {
        let col = parts[j % parts.len()].0 / coded.tile;
        let path = eigenlight::web::pyramid::image_name(0, col, 0, j / parts.len());
        assert_serves_the_image(&s, &path, want);
    }
    assert_page_holds_the_cli_codes(&s, &model, "mt.safetensors (level 0)");
    let dir = tempfile::tempdir().unwrap();
    let light = "light=0.3,-0.4,0.8&exposure=0";
    let want = cli_relight_at(
        root,
        "mt.safetensors",
        &["--light", "0.3,-0.4,0.8", "--exposure", "0"],
        dir.path(),
        "tiled",
    );
    let page = page_frame_sized(&format!("{}index.html?{light}&test=1", s.url), TW, TH);
    let psnr = eigenlight::metrics::psnr(&want.pixels, &page.pixels);
    eprintln!("tiled page, level 0 vs CLI: PSNR {psnr:.2} dB");
    assert!(psnr >= 35.0, "level 0 differs from the CLI: {psnr:.2} dB");
    // Zoom 1/4 shows level 2: each canvas pixel one 4 × 4 block, whose
    // codes are means within a slot: light added, so the CLI's block means
    // are taken of linear values.
    use eigenlight::color::{linear_to_srgb, srgb_to_linear};
    let (zw, zh) = (TW.div_ceil(4), TH.div_ceil(4));
    let page = page_frame_sized(
        &format!("{}index.html?{light}&test=1&zoom=0.25", s.url),
        zw,
        zh,
    );
    let mut block = RgbImage::new(zw, zh);
    for y in 0..zh {
        for x in 0..zw {
            for ch in 0..3 {
                let (mut sum, mut n) = (0.0f32, 0);
                for yy in 4 * y..(4 * y + 4).min(TH) {
                    for xx in 4 * x..(4 * x + 4).min(TW) {
                        sum += srgb_to_linear(want.pixels[(yy * TW + xx) * 3 + ch]);
                        n += 1;
                    }
                }
                block.pixels[(y * zw + x) * 3 + ch] = linear_to_srgb(sum / n as f32);
            }
        }
    }
    let psnr = eigenlight::metrics::psnr(&block.pixels, &page.pixels);
    eprintln!("tiled page, level 2 vs the CLI's linear 4×4 means: PSNR {psnr:.2} dB");
    // Where a block mixes slots (a sphere's rim) its pixel is one slot's, not the
    // blend: the floor and the spheres' insides agree, the rims less.
    assert!(
        psnr >= 25.0,
        "level 2 is not the CLI's picture: {psnr:.2} dB"
    );
}

/// A tile missing from a pyramid's folder (a partial upload) stops the
/// page with an error that names the file, not a picture with a hole.
#[test]
fn a_missing_tile_is_named() {
    use eigenlight::web::pyramid::image_name;
    let root = tiled_fixture();
    let out = tempfile::tempdir().unwrap();
    let site = out.path().join("site");
    let run = eigenlight_cmd(root)
        .args(["export-web", "mt.safetensors", "-o"])
        .arg(&site)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let gone = image_name(0, 1, 0, 3);
    std::fs::remove_file(site.join(&gone)).unwrap();
    let served = std::sync::Arc::new(eigenlight::web::Site::from_dir(&site).unwrap());
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    // (The server thread ends with the test binary.)
    std::thread::spawn(move || eigenlight::web::serve(listener, served));
    let r = page_report(
        &format!("http://{addr}/index.html?light=0.3,-0.4,0.8&test=1"),
        &[format!("--window-size={TW},{}", TH.max(240))],
    );
    assert_eq!(r.kind, "error", "{r:?}");
    assert!(
        r.text.contains(&gone) && r.text.contains("404"),
        "the error does not name {gone}: {}",
        r.text
    );
}
