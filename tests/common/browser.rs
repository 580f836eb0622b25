//! Headless Chromium for the browser tests (`tests/suite/web.rs`,
//! `tests/suite/openlime.rs`): WebGL 2 on SwiftShader. Without Chromium the tests
//! fail with a message saying how to install it; `EIGENLIGHT_CHROMIUM`
//! names another Chromium-like binary.

use std::io::Read;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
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

/// Runs headless Chromium on `url` with `extra` arguments in real time (no
/// virtual clock: a page that waits on its network and its GPU waits as
/// long as they take) until `done()` holds or `limit` has passed, then
/// stops it. Whether `done()` held, and Chromium's log (the page's console
/// messages among it, as `…:CONSOLE…` lines at their level).
pub fn run_chromium_until(
    url: &str,
    extra: &[String],
    done: impl Fn() -> bool,
    limit: Duration,
) -> (bool, String) {
    let mut run = Running::start(url, extra);
    let started = Instant::now();
    let finished = loop {
        if done() {
            break true;
        }
        if run.child.try_wait().unwrap().is_some() || started.elapsed() > limit {
            break done();
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    run.stop();
    (finished, run.output().1)
}

/// What the page logged with the viewer's `report` (a console line
/// `eigenlight-KIND TEXT`): its kind and text.
#[derive(Debug)]
pub struct PageReport {
    /// `frame`, `selftest` or `error`.
    pub kind: String,
    /// What follows the kind.
    pub text: String,
}

/// Runs headless Chromium on `url` in real time until the page logs a
/// report (the viewer's `report`: the first frame's pixels in `?test=1`, a
/// self test's result, or an error) or 90 s have passed (a failure). Unlike
/// a virtual-time budget, it waits for work the page does off its main
/// thread (image decoding), however loaded the machine is.
pub fn page_report(url: &str, extra: &[String]) -> PageReport {
    let mut run = Running::start(url, extra);
    let started = Instant::now();
    loop {
        let found = find_report(&run.stderr_so_far.lock().unwrap());
        if let Some(r) = found {
            run.stop();
            return r;
        }
        if run.child.try_wait().unwrap().is_some() || started.elapsed() > Duration::from_secs(90) {
            run.stop();
            let log = run.output().1;
            if let Some(r) = find_report(&log) {
                return r;
            }
            panic!("{url}: the page reported nothing within 90 s; Chromium's log:\n{log}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The first report in a Chromium log: a console line whose message is
/// `eigenlight-KIND TEXT` (Chromium writes `… "MESSAGE", source: URL (LINE)`).
fn find_report(log: &str) -> Option<PageReport> {
    log.lines().filter(|l| l.contains("CONSOLE")).find_map(|l| {
        let start = l.find("\"eigenlight-")? + "\"eigenlight-".len();
        let end = l.rfind("\", source: ")?;
        let message = l.get(start..end)?;
        let (kind, text) = message.split_once(' ').unwrap_or((message, ""));
        Some(PageReport {
            kind: kind.to_string(),
            text: text.to_string(),
        })
    })
}

/// A Chromium process and the threads reading its output.
struct Running {
    child: std::process::Child,
    stdout: std::thread::JoinHandle<String>,
    stderr: std::thread::JoinHandle<String>,
    /// Stderr as read so far (all of it once Chromium has ended).
    stderr_so_far: Arc<Mutex<String>>,
    _profile: tempfile::TempDir,
}

impl Running {
    fn start(url: &str, extra: &[String]) -> Running {
        let profile = tempfile::tempdir().unwrap();
        let mut command = Command::new(chromium());
        command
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
            .arg(format!("--user-data-dir={}", profile.path().display()))
            // Its singleton socket's folder (org.chromium.Chromium.*) goes
            // in TMPDIR and stays when the browser is stopped: inside the
            // profile, it goes with it.
            .env("TMPDIR", profile.path())
            .args(["--enable-logging=stderr", "--v=0"])
            .args(extra)
            .arg(url)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        // Its own process group, so that stopping it stops its renderer and
        // GPU processes too (they hold the output pipes open).
        std::os::unix::process::CommandExt::process_group(&mut command, 0);
        let mut child = command
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start Chromium ({e}): {INSTALL_HINT}"));
        // Read in chunks into a shared string, so that a report can be
        // seen while Chromium still runs.
        // (The shared string gets each chunk as it comes; a character split
        // between chunks shows there as a replacement, which the reports,
        // ASCII, never hold. What comes back at the end is decoded whole.)
        let read = |pipe: Option<Box<dyn Read + Send>>, so_far: Option<Arc<Mutex<String>>>| {
            std::thread::spawn(move || {
                let mut bytes = Vec::new();
                if let Some(mut p) = pipe {
                    let mut chunk = [0u8; 1 << 16];
                    while let Ok(n) = p.read(&mut chunk) {
                        if n == 0 {
                            break;
                        }
                        bytes.extend_from_slice(&chunk[..n]);
                        if let Some(so_far) = &so_far {
                            so_far
                                .lock()
                                .unwrap()
                                .push_str(&String::from_utf8_lossy(&chunk[..n]));
                        }
                    }
                }
                String::from_utf8_lossy(&bytes).into_owned()
            })
        };
        let stdout = read(
            child
                .stdout
                .take()
                .map(|p| Box::new(p) as Box<dyn Read + Send>),
            None,
        );
        let stderr_so_far = Arc::new(Mutex::new(String::new()));
        let stderr = read(
            child
                .stderr
                .take()
                .map(|p| Box::new(p) as Box<dyn Read + Send>),
            Some(stderr_so_far.clone()),
        );
        Running {
            child,
            stdout,
            stderr,
            stderr_so_far,
            _profile: profile,
        }
    }

    /// Ends Chromium's process group: asked to quit, then killed if it
    /// is still there after 5 s.
    fn stop(&mut self) {
        let group = -(self.child.id() as i32);
        // SAFETY: signals to the process group of the child we started.
        unsafe { libc::kill(group, libc::SIGTERM) };
        let asked = Instant::now();
        // Looked at without reaping it: until it is reaped its group's id
        // stays its own.
        let exited = || {
            // SAFETY: waitid on our own child, WNOWAIT leaves it unreaped.
            let mut info: libc::siginfo_t = unsafe { std::mem::zeroed() };
            let r = unsafe {
                libc::waitid(
                    libc::P_PID,
                    self.child.id(),
                    &mut info,
                    libc::WEXITED | libc::WNOHANG | libc::WNOWAIT,
                )
            };
            // SAFETY: filled by waitid; 0 while the child runs.
            r != 0 || unsafe { info.si_pid() } != 0
        };
        while !exited() && asked.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(20));
        }
        // SAFETY: as above; the group's leader may have ended, its members not.
        unsafe { libc::kill(group, libc::SIGKILL) };
        let _ = self.child.wait();
    }

    /// Stdout and stderr, once Chromium has ended.
    fn output(self) -> (String, String) {
        (self.stdout.join().unwrap(), self.stderr.join().unwrap())
    }
}
