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
    // 15 virtual seconds unless `extra` names its own budget (Chromium
    // takes the first of two).
    let budget = (!extra
        .iter()
        .any(|a| a.starts_with("--virtual-time-budget=")))
    .then(|| "--virtual-time-budget=15000".to_string());
    let args: Vec<String> = budget.into_iter().chain(extra.iter().cloned()).collect();
    let mut run = Running::start(url, &args, log);
    let started = Instant::now();
    loop {
        if run.child.try_wait().unwrap().is_some() {
            break;
        }
        if started.elapsed() > Duration::from_secs(90) {
            run.stop();
            panic!("chromium took over 90 s on {url}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    run.output()
}

/// Runs headless Chromium on `url` with `extra` arguments in real time (no
/// virtual clock: a page that waits on its network and its GPU waits as
/// long as they take) until `done()` holds or `limit` has passed, then
/// stops it. Whether `done()` held, and Chromium's log (as
/// [`run_chromium_logged`]'s).
pub fn run_chromium_until(
    url: &str,
    extra: &[String],
    done: impl Fn() -> bool,
    limit: Duration,
) -> (bool, String) {
    let mut run = Running::start(url, extra, true);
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

/// A Chromium process and the threads reading its output.
struct Running {
    child: std::process::Child,
    stdout: std::thread::JoinHandle<String>,
    stderr: std::thread::JoinHandle<String>,
    _profile: tempfile::TempDir,
}

impl Running {
    fn start(url: &str, extra: &[String], log: bool) -> Running {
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
            .args(if log {
                &["--enable-logging=stderr", "--v=0"][..]
            } else {
                &[]
            })
            .args(extra)
            .arg(url)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(if log { Stdio::piped() } else { Stdio::null() });
        // Its own process group, so that stopping it stops its renderer and
        // GPU processes too (they hold the output pipes open).
        std::os::unix::process::CommandExt::process_group(&mut command, 0);
        let mut child = command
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
        Running {
            child,
            stdout,
            stderr,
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
