//! Headless Chromium for the browser tests (`tests/web.rs`,
//! `tests/openlime.rs`): WebGL 2 on SwiftShader. Without Chromium the tests
//! fail with a message saying how to install it; `EIGENLIGHT_CHROMIUM`
//! names another Chromium-like binary.

use std::io::Read;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// How to get Chromium, for failure messages.
pub const INSTALL_HINT: &str = "install Chromium (Debian/Ubuntu: apt-get install -y chromium; \
     CI's .ci/run does) or set EIGENLIGHT_CHROMIUM to a Chromium binary";

/// The Chromium binary, or a failure that says how to install it.
pub fn chromium() -> PathBuf {
    if let Some(p) = std::env::var_os("EIGENLIGHT_CHROMIUM") {
        let p = PathBuf::from(p);
        assert!(
            p.is_file(),
            "EIGENLIGHT_CHROMIUM={} is not a file: {INSTALL_HINT}",
            p.display()
        );
        return p;
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    for name in [
        "chromium",
        "chromium-browser",
        "google-chrome",
        "google-chrome-stable",
    ] {
        for dir in std::env::split_paths(&path) {
            let p = dir.join(name);
            if p.is_file() {
                return p;
            }
        }
    }
    panic!(
        "Chromium is not installed, so the web viewer cannot be tested in a browser: {INSTALL_HINT}"
    );
}

/// Runs headless Chromium on `url` with `extra` arguments; its stdout.
pub fn run_chromium(url: &str, extra: &[String]) -> String {
    run_chromium_logged(url, extra, false).0
}

/// [`run_chromium`]; with `log`, Chromium also prints its log (the page's
/// console messages among it, as `…:CONSOLE…` lines at their level) and
/// that comes back as the second string.
pub fn run_chromium_logged(url: &str, extra: &[String], log: bool) -> (String, String) {
    let profile = tempfile::tempdir().unwrap();
    let mut child = Command::new(chromium())
        .args([
            "--headless",
            "--no-sandbox",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-extensions",
            "--no-first-run",
            "--no-default-browser-check",
            "--force-device-scale-factor=1",
            "--hide-scrollbars",
        ])
        // 15 virtual seconds unless `extra` names its own budget (Chromium
        // takes the first of two).
        .args(
            (!extra
                .iter()
                .any(|a| a.starts_with("--virtual-time-budget=")))
            .then_some("--virtual-time-budget=15000"),
        )
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .args(if log {
            &["--enable-logging=stderr", "--v=0"][..]
        } else {
            &[]
        })
        .args(extra)
        .arg(url)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(if log { Stdio::piped() } else { Stdio::null() })
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start Chromium ({e}): {INSTALL_HINT}"));
    let read = |pipe: Option<Box<dyn Read + Send>>| {
        std::thread::spawn(move || {
            let mut s = String::new();
            if let Some(mut p) = pipe {
                let _ = p.read_to_string(&mut s);
            }
            s
        })
    };
    let stdout = read(
        child
            .stdout
            .take()
            .map(|p| Box::new(p) as Box<dyn Read + Send>),
    );
    let stderr = read(
        child
            .stderr
            .take()
            .map(|p| Box::new(p) as Box<dyn Read + Send>),
    );
    let started = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        if started.elapsed() > Duration::from_secs(90) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("chromium took over 90 s on {url}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    (stdout.join().unwrap(), stderr.join().unwrap())
}
