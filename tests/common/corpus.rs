//! The reliability corpus's one helper (issues 11 and 32): a bad case must
//! end with an exit status from 1 to 99 (no panic, no signal), an error that
//! names the culprit, nothing half-written, no input changed, and memory
//! bounded.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// What one run of the binary gave back.
#[derive(Debug)]
pub struct Run {
    /// The exit status code (`None` when a signal ended the process).
    pub code: Option<i32>,
    /// The signal that ended it, if any.
    pub signal: Option<i32>,
    /// Standard output.
    pub stdout: String,
    /// Standard error.
    pub stderr: String,
    /// Peak resident memory of the process, bytes.
    pub max_rss: u64,
    /// Wall time.
    pub elapsed: Duration,
}

impl Run {
    /// The run as text for an assertion message.
    pub fn dump(&self) -> String {
        format!(
            "code: {:?} signal: {:?} peak RSS {:.1} MB in {:.2} s\n--- stdout ---\n{}\n--- stderr ---\n{}",
            self.code,
            self.signal,
            self.max_rss as f64 / 1e6,
            self.elapsed.as_secs_f64(),
            self.stdout,
            self.stderr
        )
    }

    /// Whether the process exited with status 0.
    pub fn success(&self) -> bool {
        self.code == Some(0)
    }
}

/// How to start one run.
#[derive(Debug, Clone)]
pub struct Launch<'a> {
    /// Arguments after the binary's name.
    pub args: Vec<std::ffi::OsString>,
    /// Working folder.
    pub dir: &'a Path,
    /// Kill the run after this long (a hang is a failure, not a stuck test).
    pub timeout: Duration,
    /// `RLIMIT_FSIZE` for the run, bytes: a write past it fails with
    /// `EFBIG` as on a full disk (`SIGXFSZ` is ignored, so the write
    /// returns the error instead of killing the process).
    pub file_size_limit: Option<u64>,
    /// Extra environment variables.
    pub env: Vec<(&'a str, String)>,
}

impl<'a> Launch<'a> {
    /// `eigenlight ARGS` in `dir`, 60 s at most.
    pub fn new<S: AsRef<std::ffi::OsStr>>(dir: &'a Path, args: &[S]) -> Launch<'a> {
        Launch {
            args: args.iter().map(|a| a.as_ref().to_os_string()).collect(),
            dir,
            timeout: Duration::from_secs(60),
            file_size_limit: None,
            env: Vec::new(),
        }
    }

    /// Runs it to the end (or kills it at the timeout) and measures its
    /// peak memory (`wait4`'s `ru_maxrss`).
    // The child is reaped by `wait4`, which clippy does not see.
    #[allow(clippy::zombie_processes)]
    pub fn run(&self) -> Run {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_eigenlight"));
        cmd.args(&self.args)
            .current_dir(self.dir)
            .env("NO_COLOR", "1")
            .env_remove("RUST_BACKTRACE")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        for (k, v) in &self.env {
            cmd.env(k, v);
        }
        if let Some(limit) = self.file_size_limit {
            use std::os::unix::process::CommandExt;
            // SAFETY: only async-signal-safe calls between fork and exec.
            unsafe {
                cmd.pre_exec(move || {
                    libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
                    let lim = libc::rlimit {
                        rlim_cur: limit,
                        rlim_max: limit,
                    };
                    if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                    Ok(())
                });
            }
        }
        let started = Instant::now();
        let mut child = cmd.spawn().expect("cannot start the eigenlight binary");
        let pid = child.id() as libc::pid_t;
        let mut out = child.stdout.take().unwrap();
        let mut err = child.stderr.take().unwrap();
        let out_thread = std::thread::spawn(move || {
            let mut s = Vec::new();
            let _ = out.read_to_end(&mut s);
            s
        });
        let err_thread = std::thread::spawn(move || {
            let mut s = Vec::new();
            let _ = err.read_to_end(&mut s);
            s
        });
        let mut status = 0;
        // SAFETY: plain libc calls on the child's pid; `rusage` is written by wait4.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        loop {
            let r = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, &mut usage) };
            if r == pid {
                break;
            }
            if started.elapsed() > self.timeout {
                unsafe {
                    libc::kill(pid, libc::SIGKILL);
                    libc::wait4(pid, &mut status, 0, &mut usage);
                }
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let elapsed = started.elapsed();
        let stdout = String::from_utf8_lossy(&out_thread.join().unwrap()).into_owned();
        let stderr = String::from_utf8_lossy(&err_thread.join().unwrap()).into_owned();
        let (code, signal) = if libc::WIFEXITED(status) {
            (Some(libc::WEXITSTATUS(status)), None)
        } else if libc::WIFSIGNALED(status) {
            (None, Some(libc::WTERMSIG(status)))
        } else {
            (None, None)
        };
        Run {
            code,
            signal,
            stdout,
            stderr,
            max_rss: usage.ru_maxrss as u64 * 1024,
            elapsed,
        }
    }
}

/// Runs `eigenlight ARGS` in `dir` (60 s at most).
pub fn run<S: AsRef<std::ffi::OsStr>>(dir: &Path, args: &[S]) -> Run {
    Launch::new(dir, args).run()
}

/// Every file under `dir` (recursively) with its bytes' hash, length and
/// modification time; symbolic links by their target. What a case's inputs
/// were, to check that a failed or refused run changed none of them.
pub fn snapshot(dir: &Path) -> BTreeMap<PathBuf, String> {
    fn walk(dir: &Path, root: &Path, out: &mut BTreeMap<PathBuf, String>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let p = e.path();
            let rel = p.strip_prefix(root).unwrap().to_path_buf();
            let Ok(meta) = std::fs::symlink_metadata(&p) else {
                continue;
            };
            let ft = meta.file_type();
            if ft.is_symlink() {
                let t = std::fs::read_link(&p).unwrap_or_default();
                out.insert(rel, format!("link -> {}", t.display()));
            } else if ft.is_dir() {
                out.insert(rel.clone(), "dir".into());
                walk(&p, root, out);
            } else if ft.is_file() {
                let bytes = std::fs::read(&p).unwrap_or_default();
                out.insert(rel, format!("file {} {:016x}", bytes.len(), fnv(&bytes)));
            } else {
                out.insert(rel, "special".into());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// FNV-1a, enough to tell changed bytes apart.
fn fnv(bytes: &[u8]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for &b in bytes {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// The temporary files and folders an atomic write leaves when it fails
/// (`.eigenlight-*`, `*.tmp`), anywhere under `dir`.
pub fn temporaries(dir: &Path) -> Vec<PathBuf> {
    snapshot(dir)
        .into_keys()
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.starts_with(".eigenlight-") || n.ends_with(".tmp")
        })
        .collect()
}

/// One bad case of the corpus.
pub struct Case<'a> {
    /// A few words on the case, for the failure message.
    pub name: &'a str,
    /// The arguments (run in the case's folder).
    pub args: Vec<std::ffi::OsString>,
    /// Substrings the error message must hold (the culprit's name, ...).
    pub needles: Vec<String>,
    /// Paths (relative to the case's folder) that must not exist afterwards.
    pub absent: Vec<PathBuf>,
    /// Peak resident memory allowed, bytes.
    pub max_rss: u64,
    /// Wall time allowed before the run counts as a hang.
    pub timeout: Duration,
    /// See [`Launch::file_size_limit`].
    pub file_size_limit: Option<u64>,
    /// Paths (relative to the case's folder) whose contents may change:
    /// every other entry of the folder must be as it was before the run.
    pub may_change: Vec<PathBuf>,
}

impl<'a> Case<'a> {
    /// A case with the defaults: 1 GB of memory, 60 s, nothing may change.
    pub fn new<S: AsRef<std::ffi::OsStr>>(name: &'a str, args: &[S], needles: &[&str]) -> Case<'a> {
        Case {
            name,
            args: args.iter().map(|a| a.as_ref().to_os_string()).collect(),
            needles: needles.iter().map(|s| s.to_string()).collect(),
            absent: Vec::new(),
            max_rss: 1 << 30,
            timeout: Duration::from_secs(60),
            file_size_limit: None,
            may_change: Vec::new(),
        }
    }

    /// Paths that must not exist after the run.
    pub fn absent(mut self, paths: &[&str]) -> Self {
        self.absent.extend(paths.iter().map(PathBuf::from));
        self
    }

    /// A lower memory bound.
    pub fn max_rss_mb(mut self, mb: u64) -> Self {
        self.max_rss = mb << 20;
        self
    }

    /// A shorter or longer hang limit.
    pub fn timeout_s(mut self, s: u64) -> Self {
        self.timeout = Duration::from_secs(s);
        self
    }

    /// Writes fail past `bytes` a file, as on a full disk.
    pub fn file_size_limit(mut self, bytes: u64) -> Self {
        self.file_size_limit = Some(bytes);
        self
    }

    /// Paths that may change (a log, say).
    pub fn may_change(mut self, paths: &[&str]) -> Self {
        self.may_change.extend(paths.iter().map(PathBuf::from));
        self
    }

    /// Runs the case in `dir`, after `setup` filled it, and checks every
    /// rule; returns the run for more checks.
    pub fn check_in(&self, dir: &Path) -> Run {
        let before = snapshot(dir);
        let launch = Launch {
            args: self.args.clone(),
            dir,
            timeout: self.timeout,
            file_size_limit: self.file_size_limit,
            env: Vec::new(),
        };
        let r = launch.run();
        let case = self.name;
        assert!(
            r.signal.is_none() && matches!(r.code, Some(1..=99)),
            "{case}: expected an exit status from 1 to 99\n{}",
            r.dump()
        );
        assert!(
            !r.stderr.contains("panicked"),
            "{case}: panic\n{}",
            r.dump()
        );
        assert!(r.stderr.contains("error"), "{case}: no error\n{}", r.dump());
        for n in &self.needles {
            assert!(
                r.stderr.contains(n.as_str()),
                "{case}: stderr lacks {n:?}\n{}",
                r.dump()
            );
        }
        for o in &self.absent {
            assert!(
                std::fs::symlink_metadata(dir.join(o)).is_err(),
                "{case}: {} was written\n{}",
                o.display(),
                r.dump()
            );
        }
        let stray = temporaries(dir);
        assert!(
            stray.is_empty(),
            "{case}: temporaries left: {stray:?}\n{}",
            r.dump()
        );
        let after = snapshot(dir);
        for (path, was) in &before {
            if self.may_change.iter().any(|m| path.starts_with(m)) {
                continue;
            }
            assert_eq!(
                after.get(path),
                Some(was),
                "{case}: input {} changed\n{}",
                path.display(),
                r.dump()
            );
        }
        for path in after.keys() {
            if !before.contains_key(path) && !self.may_change.iter().any(|m| path.starts_with(m)) {
                panic!(
                    "{case}: {} was written by a failed run\n{}",
                    path.display(),
                    r.dump()
                );
            }
        }
        assert!(
            r.max_rss <= self.max_rss,
            "{case}: peak RSS {:.0} MB over {:.0} MB\n{}",
            r.max_rss as f64 / 1e6,
            self.max_rss as f64 / 1e6,
            r.dump()
        );
        r
    }

    /// Runs the case in a fresh temporary folder filled by `setup`.
    pub fn check(&self, setup: impl FnOnce(&Path)) -> Run {
        let t = tempfile::tempdir().unwrap();
        setup(t.path());
        self.check_in(t.path())
    }
}

/// A small dataset folder `D` of `w`×`h` 8-bit PNG images under `lights`
/// (rendered by the binary: the relief scene), in `dir`.
pub fn png_dome(dir: &Path, lights: &str, size: &str) -> PathBuf {
    let r = run(
        dir,
        &[
            "render-olat",
            "-o",
            "D",
            "--scene",
            "relief",
            "--lights",
            lights,
            "--format",
            "png",
            "--size",
            size,
            "--quiet",
        ],
    );
    assert!(r.success(), "render-olat failed\n{}", r.dump());
    dir.join("D")
}

/// A model `m.safetensors` in `dir`, compressed from a small PNG dome `D`.
pub fn small_model(dir: &Path) -> PathBuf {
    png_dome(dir, "dome:12", "16x12");
    let r = run(
        dir,
        &[
            "compress",
            "D",
            "-o",
            "m.safetensors",
            "--grid",
            "7",
            "--quiet",
        ],
    );
    assert!(r.success(), "compress failed\n{}", r.dump());
    dir.join("m.safetensors")
}
