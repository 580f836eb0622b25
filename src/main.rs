//! The `eigenlight` command line: a thin layer over the library.

mod cli;

use clap::Parser;
use std::io::Write;
use std::process::ExitCode;

fn main() -> ExitCode {
    // Rust ignores SIGPIPE, so a closed stdout/stderr pipe makes print!
    // panic; take the usual Unix behaviour instead: end quietly.
    // The web server keeps SIGPIPE ignored: one client closing early must
    // not end it.
    let args = cli::Cli::parse();
    #[cfg(unix)]
    if !matches!(args.command, cli::Command::View(_)) {
        // SAFETY: setting a signal's disposition to its default, before any
        // thread starts, has no preconditions.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    // Ctrl-C / SIGTERM remove the temporary files of writes in progress.
    if let Err(e) = eigenlight::atomic::install_interrupt_cleanup() {
        let _ = writeln!(std::io::stderr(), "warning: {e}");
    }
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let _ = writeln!(std::io::stderr(), "error: {}", cli::describe(&e));
            ExitCode::FAILURE
        }
    }
}
