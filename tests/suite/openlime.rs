//! `eigenlight export-relight` in a real OpenLIME page: OpenLIME 1.2.6
//! (`../shared/vendor/openlime` beside the repository: third-party, GPL-3,
//! for tests only; never copied into the project) and its minimal page,
//! served with the export over HTTP on 127.0.0.1 and drawn by headless
//! Chromium (WebGL 2 on SwiftShader). The page sets lights with its
//! `setLightXY`, the canvas is read until two reads agree, and compared with
//! `eigenlight relight --light` of the same model (8-bit PSNR over every
//! pixel: the page's canvas is the image's size, 320×240, and OpenLIME
//! fits the image to it one to one).
//!
//! Measured (2026-12-23, SwiftShader, the 320×240 relief coin under a
//! 49-light JPEG dome, `compress` and `export-relight` defaults: 21
//! planes, grid 25): see [`OPENLIME_FLOOR_DB`]. The page's console must stay
//! free of errors and the server must answer every request (no 404: a
//! layer created with `normals: true` loads `normals.jpg`).
//!
//! The tests need Chromium (as `tests/suite/web.rs`: they fail with a message
//! saying how to install it) and the vendored OpenLIME (they fail naming
//! the folder they looked in).

use crate::common;

use common::browser::run_chromium_until;
use common::{Made, made, ok};
use eigenlight::image::Encoding;
use eigenlight::image::RgbImage;
use eigenlight::input::imageio::read_rgb;
use eigenlight::metrics::psnr_8bit;
use eigenlight::precompute::normals::angle_deg;
use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

const W: usize = 320;
const H: usize = 240;

/// The longest a page may take to post its result (real time; the driver's
/// own waits end sooner, at 2,000 frames for the textures).
const PAGE_LIMIT: std::time::Duration = std::time::Duration::from_secs(150);

/// The floor of the page against `relight --light` (8-bit PSNR) at the
/// three lights of [`LIGHTS`] (the issue's target). Measured at the
/// defaults (grid 25, 21 planes): 39.54, 39.07 and 38.89 dB (38.94, 39.18
/// and 39.05 projected from every node, `--node-stride 1`); at grid 24
/// the zenith was 37.96 (the README of the vendored OpenLIME: 38–42 dB for
/// a coin at 24 planes). The page against `relight` at the light mirrored
/// in y ([`MIRRORED_CEILING_DB`]) checks the axes.
const OPENLIME_FLOOR_DB: f64 = 37.0;

/// The page at light 1 against `relight --light` at that light mirrored
/// (y → −y) stays below this (8-bit PSNR), so a flipped axis fails:
/// measured 29.05 dB.
const MIRRORED_CEILING_DB: f64 = 33.0;

/// The tiled page against the single-image page (8-bit PSNR): measured
/// 58.3–61.6 dB at [`LIGHTS`]. Within the first full-size tile the pages
/// are at most 2–3 levels apart (its JPEG blocks are the whole plane's;
/// OpenLIME's tile texture coordinates filter a little), in the second up
/// to 21 (it starts at column 255, so its JPEG blocks, and their errors,
/// are its own: the tiled page is as far from `relight --light` as the
/// single one, 39.54 / 39.07 / 38.89 dB both).
const DEEPZOOM_SAME_DB: f64 = 55.0;

/// Most levels the first tile's columns of the tiled page may differ from
/// the single-image page (measured 2–3).
const DEEPZOOM_FIRST_TILE_LEVELS: u32 = 4;

/// Columns of the first full-size Deep Zoom tile not shared with the
/// second (which repeats column 255 as its overlap).
const DEEPZOOM_TILE_0: usize = 255;

/// The lights set in the page, (x, y) with z = √(1 − x² − y²).
const LIGHTS: [[f64; 2]; 3] = [[0.0, 0.0], [0.5, 0.3], [-0.6, 0.2]];

fn vendor() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/vendor/openlime");
    assert!(
        dir.join("openlime.min.js").is_file() && dir.join("page.html").is_file(),
        "{} holds no openlime.min.js and page.html: the OpenLIME tests need the project's \
         shared folder beside the repository (CI clones it so)",
        dir.display()
    );
    dir
}

/// A 320×240 relief coin under a 49-light JPEG dome, compressed with the
/// defaults (`m.safetensors`), exported with the defaults (`rl/`), and its
/// true normals (`truth.png`), made once.
fn fixture() -> &'static Made {
    static F: OnceLock<Made> = OnceLock::new();
    F.get_or_init(|| {
        let size = format!("{W}x{H}");
        made(&[
            &[
                "render-olat",
                "--scene",
                "relief",
                "--lights",
                "dome:49",
                "--format",
                "jpg",
                "--size",
                &size,
                "--normals",
                "truth.png",
                "-o",
                "dome",
            ],
            &["compress", "dome", "-o", "m.safetensors"],
            &["export-relight", "m.safetensors", "-o", "rl"],
        ])
    })
}

/// A static HTTP server on 127.0.0.1 for one test: `/openlime/NAME` is the
/// vendored file (`page.html` with [`DRIVER`] added before `</body>`,
/// `page-normals.html` that page with its layer made with `normals: true`,
/// `page-deepzoom.html` with layout `deepzoom`),
/// `/export/PATH` a file under the test's folder; a `POST /result` is the
/// driver's report, kept for [`run_page`]. It logs every request's path and
/// status.
struct Server {
    addr: String,
    log: Arc<Mutex<Vec<(String, u16)>>>,
    result: Arc<Mutex<Option<String>>>,
}

/// Runs in the page after OpenLIME's own script: waits for the layer and
/// its textures, sets the `mode` of the query (if any) and each light of
/// `lights` (JSON [[x, y], …]), reads the canvas until two reads agree,
/// then draws each mode of `modes` (comma-separated) and counts its
/// uniforms, and posts `{grabs, errors, info, limits, modes}` as JSON to
/// `/result`. Every wait is on the page's own state (the layer's tiles all
/// loaded, two equal reads), counted in frames of real time.
/// Errors: the page's own `limeErrors`, `console.error` calls and
/// unhandled rejections.
const DRIVER: &str = r#"<script>
(() => {
  const errors = window.limeErrors || [];
  const consoleError = console.error.bind(console);
  console.error = (...a) => { errors.push('console.error: ' + a.join(' ')); consoleError(...a); };
  window.addEventListener('unhandledrejection', e => errors.push('rejection: ' + String(e.reason)));
  (async () => {
    const out = document.createElement('pre'); out.id = 'result';
    const res = { grabs: [], errors };
    try {
      await window.layerReady;
      const gl = document.querySelector('.openlime canvas').getContext('webgl2');
      // The RTI program's active uniforms as vectors (an array element or
      // a vector one each, a matrix a vector a column; samplers none),
      // less the vertex shader's u_matrix: what the fragment shader holds.
      const uniforms = () => {
        const p = window.layer.shader.program;
        const columns = { [gl.FLOAT_MAT3]: 3, [gl.FLOAT_MAT4]: 4 };
        let vectors = 0, samplers = 0;
        for (let i = 0; i < gl.getProgramParameter(p, gl.ACTIVE_UNIFORMS); i++) {
          const u = gl.getActiveUniform(p, i);
          if (u.name === 'u_matrix') continue;
          if (u.type === gl.SAMPLER_2D) { samplers += u.size; continue; }
          vectors += u.size * (columns[u.type] || 1);
        }
        return { vectors, samplers };
      };
      const frame = () => new Promise(r => requestAnimationFrame(() => r()));
      // Ready is the description; the textures come later: wait until
      // every tile has all of them (tile.missing counts them down).
      const loaded = () => window.layer.tiles.size > 0 &&
        [...window.layer.tiles.values()].every(t => t.missing === 0);
      for (let i = 0; i < 2000 && !loaded(); i++) await frame();
      if (!loaded()) errors.push('driver: the textures did not load');
      const q = new URLSearchParams(location.search);
      const mode = q.get('mode');
      if (mode) { window.layer.shader.setMode(mode); window.lime.redraw(); }
      for (const [x, y] of JSON.parse(q.get('lights') || '[]')) {
        window.setLightXY(x, y);
        let prev = null, cur = null;
        for (let i = 0; i < 300 && (cur === null || cur !== prev); i++) {
          await frame();
          prev = cur;
          cur = window.grab();
        }
        res.grabs.push(cur);
      }
      res.info = window.info();
      // Each mode of `modes` in turn, drawn until two reads agree (the
      // program rebuilt), and its uniforms.
      res.modes = {};
      for (const m of (q.get('modes') || '').split(',').filter(m => m)) {
        window.layer.shader.setMode(m); window.lime.redraw();
        let prev = null, cur = null;
        for (let i = 0; i < 300 && (cur === null || cur !== prev); i++) {
          await frame();
          prev = cur;
          cur = window.grab();
        }
        res.modes[m] = uniforms();
      }
      res.limits = { fragmentUniformVectors: gl.getParameter(gl.MAX_FRAGMENT_UNIFORM_VECTORS),
                     textureUnits: gl.getParameter(gl.MAX_TEXTURE_IMAGE_UNITS) };
    } catch (e) { errors.push('driver: ' + String(e && e.stack || e)); }
    out.textContent = JSON.stringify(res);
    document.body.appendChild(out);
    await fetch('/result', { method: 'POST', body: out.textContent });
  })();
})();
</script>
"#;

fn content_type(path: &str) -> &'static str {
    match path.rsplit('.').next() {
        Some("html") => "text/html; charset=utf-8",
        Some("js") => "text/javascript",
        Some("json") => "application/json",
        Some("jpg") => "image/jpeg",
        Some("dzi") | Some("xml") => "application/xml",
        _ => "application/octet-stream",
    }
}

/// The page with the driver and each (text, replacement) of `changes`
/// made in it (`page-normals.html`: the layer with `normals: true`;
/// `page-deepzoom.html`: layout `deepzoom`).
fn page(vendor: &Path, changes: &[(&str, &str)]) -> Vec<u8> {
    let text = std::fs::read_to_string(vendor.join("page.html")).unwrap();
    let mut text = text.replacen("</body>", &format!("{DRIVER}</body>"), 1);
    for (from, to) in changes {
        assert!(
            text.contains(from),
            "the vendored page.html has no {from:?}"
        );
        text = text.replacen(from, to, 1);
    }
    text.into_bytes()
}

impl Server {
    fn start(root: &Path) -> Server {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let log = Arc::new(Mutex::new(Vec::new()));
        let result = Arc::new(Mutex::new(None));
        let (root, vendor, log2, result2) =
            (root.to_path_buf(), vendor(), log.clone(), result.clone());
        std::thread::spawn(move || {
            for stream in listener.incoming() {
                let Ok(stream) = stream else { continue };
                let (root, vendor, log, result) =
                    (root.clone(), vendor.clone(), log2.clone(), result2.clone());
                std::thread::spawn(move || serve(stream, &root, &vendor, &log, &result));
            }
        });
        Server { addr, log, result }
    }

    /// Requests answered with anything but 200, besides Chromium's own
    /// `/favicon.ico`.
    fn failures(&self) -> Vec<(String, u16)> {
        self.log
            .lock()
            .unwrap()
            .iter()
            .filter(|(p, s)| *s != 200 && p != "/favicon.ico")
            .cloned()
            .collect()
    }

    fn requested(&self, path: &str) -> bool {
        self.log.lock().unwrap().iter().any(|(p, _)| p == path)
    }
}

fn serve(
    mut stream: TcpStream,
    root: &Path,
    vendor: &Path,
    log: &Mutex<Vec<(String, u16)>>,
    result: &Mutex<Option<String>>,
) {
    let mut reader = BufReader::new(stream.try_clone().unwrap());
    let mut line = String::new();
    // A connection closed before its request (Chromium opens spare ones,
    // and stopping it closes them) is no request.
    if reader.read_line(&mut line).unwrap_or(0) == 0 || line.trim().is_empty() {
        return;
    }
    let mut length = 0usize;
    loop {
        let mut h = String::new();
        if reader.read_line(&mut h).unwrap_or(0) == 0 || h.trim().is_empty() {
            break;
        }
        if let Some((name, value)) = h.split_once(':')
            && name.trim().eq_ignore_ascii_case("content-length")
        {
            length = value.trim().parse().unwrap_or(0);
        }
    }
    let target = line.split(' ').nth(1).unwrap_or("/");
    let path = target.split('?').next().unwrap_or("/").to_string();
    let safe = !path.split('/').any(|c| c == "..");
    let body = if !safe {
        None
    } else if line.starts_with("POST ") && path == "/result" {
        let mut text = vec![0u8; length];
        std::io::Read::read_exact(&mut reader, &mut text)
            .ok()
            .map(|()| {
                *result.lock().unwrap() = Some(String::from_utf8_lossy(&text).into_owned());
                b"ok".to_vec()
            })
    } else if let Some(name) = path.strip_prefix("/openlime/") {
        match name {
            "page.html" => Some(page(vendor, &[])),
            "page-normals.html" => Some(page(vendor, &[("normals: false", "normals: true")])),
            "page-deepzoom.html" => {
                Some(page(vendor, &[("layout: 'image'", "layout: 'deepzoom'")]))
            }
            _ if !name.contains('/') => std::fs::read(vendor.join(name)).ok(),
            _ => None,
        }
    } else if let Some(rest) = path.strip_prefix("/export/") {
        std::fs::read(root.join(rest)).ok()
    } else {
        None
    };
    let status = if body.is_some() { 200 } else { 404 };
    log.lock().unwrap().push((path.clone(), status));
    let body = body.unwrap_or_else(|| b"not found".to_vec());
    let head = format!(
        "HTTP/1.1 {status} {}\r\nContent-Type: {}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        if status == 200 { "OK" } else { "Not Found" },
        content_type(&path),
        body.len()
    );
    let _ = stream.write_all(head.as_bytes());
    let _ = stream.write_all(&body);
    let _ = stream.flush();
}

/// What the page reported.
struct PageRun {
    grabs: Vec<RgbImage>,
    info: serde_json::Value,
    limits: serde_json::Value,
    /// Per mode of the query's `modes`: the RTI program's fragment uniform
    /// vectors and samplers in use.
    modes: serde_json::Value,
    /// The driver's errors and Chromium's console lines above INFO.
    errors: Vec<String>,
}

fn base64(text: &str) -> Vec<u8> {
    let value = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("{:?} is not base64", c as char),
    };
    let digits: Vec<u8> = text.bytes().filter(|&c| c != b'=').map(value).collect();
    digits
        .chunks(4)
        .flat_map(|q| {
            let n = q
                .iter()
                .enumerate()
                .fold(0u32, |a, (i, &d)| a | (d as u32) << (18 - 6 * i));
            let bytes = [(n >> 16) as u8, (n >> 8) as u8, n as u8];
            bytes.into_iter().take(q.len().saturating_sub(1))
        })
        .collect()
}

/// A canvas grab (a PNG data URL) as values code/255.
fn decode_grab(url: &str) -> RgbImage {
    let data = url
        .strip_prefix("data:image/png;base64,")
        .unwrap_or_else(|| panic!("not a PNG data URL: {:.60}", url));
    let img = image::load_from_memory(&base64(data)).unwrap().to_rgb8();
    RgbImage {
        width: img.width() as usize,
        height: img.height() as usize,
        pixels: img.as_raw().iter().map(|&b| b as f32 / 255.0).collect(),
    }
}

/// Loads `page` (`page.html` or `page-normals.html`) on the export's
/// `info.json` (a path under the server's root), in `mode` if given, and
/// sets `lights`.
fn run_page(
    s: &Server,
    page: &str,
    info: &str,
    mode: Option<&str>,
    lights: &[[f64; 2]],
    modes: &[&str],
) -> PageRun {
    let lights = serde_json::to_string(&lights).unwrap();
    let mut url = format!(
        "http://{}/openlime/{page}?url=/export/{info}&lights={}",
        s.addr,
        lights.replace('[', "%5B").replace(']', "%5D")
    );
    if let Some(m) = mode {
        url.push_str(&format!("&mode={m}"));
    }
    if !modes.is_empty() {
        url.push_str(&format!("&modes={}", modes.join(",")));
    }
    // One Chromium at a time: four SwiftShader pages at once on a small
    // machine are slow enough to make each test wait for the others.
    static BROWSER: Mutex<()> = Mutex::new(());
    let _one = BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    // In real time, until the driver posts its result: its waits are on
    // the page's state (the tiles loaded, the canvas settled), so a busy
    // machine makes the page slower, never its result different.
    s.result.lock().unwrap().take();
    let (posted, log) = run_chromium_until(
        &url,
        &[format!("--window-size={W},{H}")],
        || s.result.lock().unwrap().is_some(),
        PAGE_LIMIT,
    );
    let text = s.result.lock().unwrap().take();
    let text = text.unwrap_or_else(|| {
        panic!(
            "{url}: the page posted no result in {} s (done: {posted}); Chromium's log:\n{log}",
            PAGE_LIMIT.as_secs()
        )
    });
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut errors: Vec<String> = v["errors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e.as_str().unwrap_or_default().to_string())
        .collect();
    errors.extend(
        log.lines()
            .filter(|l| l.contains(":CONSOLE") && !l.contains("INFO:CONSOLE"))
            .map(str::to_string),
    );
    PageRun {
        grabs: v["grabs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|g| decode_grab(g.as_str().expect("a grab")))
            .collect(),
        info: v["info"].clone(),
        limits: v["limits"].clone(),
        modes: v["modes"].clone(),
        errors,
    }
}

/// `eigenlight relight MODEL --light x,y,z` as codes/255.
fn cli_light(root: &Path, model: &str, l: [f64; 2], name: &str) -> RgbImage {
    let z = (1.0 - l[0] * l[0] - l[1] * l[1]).max(0.0).sqrt();
    let light = format!("{},{},{z}", l[0], l[1]);
    let png = format!("{name}.png");
    ok(root, &["relight", model, "--light", &light, "-o", &png]);
    read_rgb(&root.join(&png), Encoding::Linear).unwrap()
}

/// PSNRs (8-bit) of the page against the CLI at each light, and the run.
fn page_vs_cli(
    s: &Server,
    page: &str,
    root: &Path,
    folder: &str,
    lights: &[[f64; 2]],
) -> (Vec<f64>, PageRun) {
    let run = run_page(s, page, &format!("{folder}/info.json"), None, lights, &[]);
    assert!(
        run.errors.is_empty(),
        "{folder}: the page logged errors: {:#?}",
        run.errors
    );
    assert_eq!(run.grabs.len(), lights.len(), "{folder}: {:?}", run.info);
    let psnrs = lights
        .iter()
        .zip(&run.grabs)
        .enumerate()
        .map(|(i, (&l, page))| {
            let want = cli_light(root, "m.safetensors", l, &format!("{folder}-cli{i}"));
            assert_eq!(
                (page.width, page.height),
                (want.width, want.height),
                "{folder}: the canvas is not the image's size"
            );
            psnr_8bit(&want.pixels, &page.pixels, false)
        })
        .collect();
    (psnrs, run)
}

fn folder_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().metadata().unwrap().len())
        .sum()
}

#[test]
fn openlime_relights_the_export_like_relight() {
    let f = fixture();
    let s = Server::start(&f.root);
    let (psnrs, run) = page_vs_cli(&s, "page.html", &f.root, "rl", &LIGHTS);
    eprintln!(
        "OpenLIME vs relight --light at {LIGHTS:?}: {psnrs:.2?} dB ({} planes, limits {})",
        run.info["nplanes"], run.limits
    );
    assert_eq!(run.info["status"], "ready", "{}", run.info);
    assert_eq!(run.info["type"], "bln", "{}", run.info);
    for (l, p) in LIGHTS.iter().zip(&psnrs) {
        assert!(
            *p >= OPENLIME_FLOOR_DB,
            "light {l:?}: OpenLIME's canvas is {p:.2} dB from relight --light (< {OPENLIME_FLOOR_DB})"
        );
    }
    // The three lights give three pictures, and y is image up in both.
    let between = psnr_8bit(&run.grabs[1].pixels, &run.grabs[2].pixels, false);
    assert!(between < 30.0, "lights 1 and 2 look alike: {between:.1} dB");
    let [x, y] = LIGHTS[1];
    let mirrored = cli_light(&f.root, "m.safetensors", [x, -y], "mirrored");
    let m = psnr_8bit(&mirrored.pixels, &run.grabs[1].pixels, false);
    eprintln!(
        "OpenLIME at {:?} vs relight at ({x}, {}): {m:.2} dB",
        LIGHTS[1], -y
    );
    assert!(
        m < MIRRORED_CEILING_DB,
        "the page at {:?} looks lit from ({x}, {}): {m:.2} dB",
        LIGHTS[1],
        -y
    );
    assert_eq!(s.failures(), vec![], "requests that failed");
}

/// The files of folder `dir` and its subfolders, by relative name.
fn tree(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let name = p.strip_prefix(dir).unwrap().to_string_lossy().into_owned();
                out.insert(name, std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

/// An export made a span of pixels at a time (`--memory 16`: six spans of
/// the coin's 76,800 pixels, each relit twice) writes the bytes of the
/// default's, which holds the whole image at once.
#[test]
fn a_banded_export_writes_the_bytes_of_the_whole_image() {
    let f = fixture();
    let args = [
        "export-relight",
        "m.safetensors",
        "-o",
        "rl-banded",
        "--memory",
        "16",
    ];
    ok(&f.root, &args);
    let (whole, banded) = (tree(&f.root.join("rl")), tree(&f.root.join("rl-banded")));
    assert_eq!(
        whole.keys().collect::<Vec<_>>(),
        banded.keys().collect::<Vec<_>>()
    );
    for (name, bytes) in &whole {
        assert!(&banded[name] == bytes, "{name} differs");
    }
}

/// `--layout deepzoom` in OpenLIME's `deepzoom` layout: the tiles (two
/// levels, two tiles side by side at full size, 1 pixel of overlap) draw
/// the picture of the single-image folder, and relight like it.
#[test]
fn openlime_deepzoom_export_matches_the_single_image() {
    let f = fixture();
    ok(
        &f.root,
        &[
            "export-relight",
            "m.safetensors",
            "-o",
            "dz",
            "--layout",
            "deepzoom",
            // Six spans of 12,800 pixels: the pyramid is written band by band.
            "--memory",
            "16",
        ],
    );
    assert!(f.root.join("dz/plane_0_files/1/1_0.jpg").is_file());
    assert!(!f.root.join("dz/plane_0.jpg").exists());
    let s = Server::start(&f.root);
    let (psnrs, tiled) = page_vs_cli(&s, "page-deepzoom.html", &f.root, "dz", &LIGHTS);
    let single = run_page(&s, "page.html", "rl/info.json", None, &LIGHTS, &[]);
    assert!(single.errors.is_empty(), "{:#?}", single.errors);
    let mut worst = Vec::new();
    for (i, (a, b)) in tiled.grabs.iter().zip(&single.grabs).enumerate() {
        let same = psnr_8bit(&b.pixels, &a.pixels, false);
        // The most levels apart in the first full-size tile's own columns
        // (its JPEG blocks are the whole plane's) and in the second's
        // (which starts a pixel left of 256: blocks of its own).
        let most = |cols: std::ops::Range<usize>| {
            let a = a.pixels.chunks(3 * W);
            a.zip(b.pixels.chunks(3 * W))
                .flat_map(|(ra, rb)| {
                    ra[cols.start * 3..cols.end * 3]
                        .iter()
                        .zip(&rb[cols.start * 3..cols.end * 3])
                        .map(|(x, y)| ((x - y).abs() * 255.0).round() as u32)
                })
                .max()
                .unwrap()
        };
        let (first, second) = (most(0..DEEPZOOM_TILE_0), most(DEEPZOOM_TILE_0..W));
        eprintln!(
            "deepzoom at {:?}: {:.2} dB from relight --light, {same:.2} dB from the single-image \
             page (most {first} levels apart in the first tile, {second} in the second)",
            LIGHTS[i], psnrs[i]
        );
        worst.push((same, first));
        assert!(
            psnrs[i] >= OPENLIME_FLOOR_DB,
            "light {:?}: {:.2} dB",
            LIGHTS[i],
            psnrs[i]
        );
    }
    assert!(
        s.requested("/export/dz/plane_0_files/1/1_0.jpg"),
        "OpenLIME drew no full-size tile"
    );
    assert_eq!(s.failures(), vec![], "requests that failed");
    for (same, first) in worst {
        assert!(
            same >= DEEPZOOM_SAME_DB,
            "tiled vs single image: {same:.2} dB"
        );
        assert!(
            first <= DEEPZOOM_FIRST_TILE_LEVELS,
            "the first tile is {first} levels from the single image"
        );
    }
}

/// A layer made with `normals: true` loads `normals.jpg` (no 404), relights
/// as before, and its `normals` mode shows the normals: within a few degrees
/// of the scene's true normals (the coin's relief; a flat or missing map is
/// tens of degrees off at the relief's slopes).
#[test]
fn openlime_normals_mode_shows_the_exported_normals() {
    let f = fixture();
    let s = Server::start(&f.root);
    let run = run_page(
        &s,
        "page-normals.html",
        "rl/info.json",
        Some("normals"),
        &[[0.0, 0.0]],
        &[],
    );
    assert!(
        run.errors.is_empty(),
        "the page logged errors: {:#?}",
        run.errors
    );
    assert!(
        s.requested("/export/rl/normals.jpg"),
        "normals.jpg was not asked for"
    );
    assert_eq!(s.failures(), vec![], "requests that failed");
    // The canvas is linear2srgb of (n + 1)/2 (OpenLIME's final pass); the
    // truth holds (n + 1)/2 as it is.
    let truth = read_rgb(&f.root.join("truth.png"), Encoding::Linear).unwrap();
    let shown = &run.grabs[0];
    let decode = |v: f32| {
        if v <= 0.04045 {
            v / 12.92
        } else {
            ((v + 0.055) / 1.055).powf(2.4)
        }
    };
    let normal = |p: &[f32], srgb: bool| -> [f32; 3] {
        let n = [0, 1, 2].map(|k| 2.0 * if srgb { decode(p[k]) } else { p[k] } - 1.0);
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(1e-6);
        n.map(|v| v / len)
    };
    // Per pixel: (the error, the true normal's tilt from +z).
    let pairs: Vec<(f64, f64)> = shown
        .pixels
        .chunks(3)
        .zip(truth.pixels.chunks(3))
        .map(|(a, b)| {
            let t = normal(b, false);
            (angle_deg(normal(a, true), t), angle_deg([0.0, 0.0, 1.0], t))
        })
        .collect();
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let all = median(pairs.iter().map(|p| p.0).collect());
    // The slopes of the relief, where a flat map would be wrong.
    let slopes: Vec<(f64, f64)> = pairs.iter().copied().filter(|p| p.1 >= 5.0).collect();
    assert!(
        slopes.len() > pairs.len() / 20,
        "{} slope pixels",
        slopes.len()
    );
    let error = median(slopes.iter().map(|p| p.0).collect());
    let tilt = median(slopes.iter().map(|p| p.1).collect());
    eprintln!(
        "OpenLIME normals mode against the true normals: median {all:.2}°; on the {} slope \
         pixels (tilt ≥ 5°, median tilt {tilt:.1}°) median {error:.2}°",
        slopes.len()
    );
    assert!(all < 4.0, "median error {all:.2}°");
    assert!(
        error < tilt / 3.0,
        "slopes: median error {error:.2}° vs tilt {tilt:.2}°"
    );
}

/// OpenLIME's shader in each mode, measured in the browser: the fragment
/// uniform vectors and samplers its program uses against what WebGL 2
/// promises every GPU (224 vectors, 16 samplers), at the most planes
/// documented for every mode of a layer without `normals: true` (42,
/// `web::relight_format`) and for mode `light` or a layer with it (48).
/// Measured (SwiftShader): mode light 3·(planes + 1) vectors (129 at 42,
/// 147 at 48), normals 5·(planes + 1) (215, 245), specular 2 more
/// (217, 247); with `normals: true` the other modes use one sampler
/// and one or two vectors.
#[test]
fn openlime_modes_fit_webgl2_at_the_documented_planes() {
    let f = fixture();
    let s = Server::start(&f.root);
    let mut over = Vec::new();
    for planes in [42, 48] {
        let folder = format!("p{planes}");
        let n = planes.to_string();
        ok(
            &f.root,
            &[
                "export-relight",
                "m.safetensors",
                "-o",
                &folder,
                "--planes",
                &n,
                // The uniforms follow the planes alone: a small grid is quick.
                "--resolution",
                "9",
            ],
        );
        for (page, modes) in [
            ("page.html", &["light", "normals", "specular"][..]),
            (
                "page-normals.html",
                &["light", "normals", "diffuse", "specular"][..],
            ),
        ] {
            let info = format!("{folder}/info.json");
            let run = run_page(&s, page, &info, None, &[[0.3, 0.2]], modes);
            assert!(run.errors.is_empty(), "{folder} {page}: {:#?}", run.errors);
            for &mode in modes {
                let u = &run.modes[mode];
                let vectors = u["vectors"].as_u64().unwrap() as usize;
                let samplers = u["samplers"].as_u64().unwrap() as usize;
                eprintln!(
                    "{planes} planes, {page} mode {mode}: {vectors} uniform vectors, {samplers} samplers"
                );
                assert!(
                    samplers <= 16,
                    "{planes} planes {page} {mode}: {samplers} samplers"
                );
                if vectors > 224 {
                    over.push((planes, page, mode, vectors));
                }
            }
        }
    }
    // 42 planes fit every mode; at 48 the modes that relight three bases
    // (the normal from the planes: page.html's normals and specular) do not.
    assert_eq!(
        over.iter().map(|o| (o.0, o.1, o.2)).collect::<Vec<_>>(),
        vec![(48, "page.html", "normals"), (48, "page.html", "specular")],
        "{over:?}"
    );
    assert_eq!(s.failures(), vec![], "requests that failed");
}

/// The grid resolution against OpenLIME at the zenith and a grazing light,
/// and the folder's bytes: what chose the default.
/// `cargo test --release --test suite openlime:: -- --ignored --nocapture`.
#[test]
#[ignore = "a measurement: prints the figures behind the default resolution"]
fn resolution_sweep() {
    let f = fixture();
    let s = Server::start(&f.root);
    let lights = [[0.0, 0.0], [0.85, 0.0]];
    for r in [24, 25, 31, 32, 33] {
        let folder = format!("r{r}");
        let res = r.to_string();
        ok(
            &f.root,
            &[
                "export-relight",
                "m.safetensors",
                "-o",
                &folder,
                "--resolution",
                &res,
            ],
        );
        let (psnrs, run) = page_vs_cli(&s, "page.html", &f.root, &folder, &lights);
        eprintln!(
            "resolution {r}: zenith {:.2} dB, grazing (0.85, 0) {:.2} dB, {} planes, {} bytes",
            psnrs[0],
            psnrs[1],
            run.info["nplanes"],
            folder_bytes(&f.root.join(&folder))
        );
    }
}
