//! SIGINT and SIGTERM: remove the temporary file in flight, say how much was
//! written, and exit with the shell's status for the signal (130, 143).
//!
//! Every temporary output is registered here while it exists (see
//! io::atomic). The handler runs on its own thread (signal-hook's iterator,
//! not a signal handler), so it can take the registry's lock: a writer that
//! is renaming its file holds the lock, so the handler sees each file either
//! still temporary (and removes it) or already in place (and leaves it).

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

static IN_FLIGHT: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());
static DONE: AtomicUsize = AtomicUsize::new(0);
static WHAT: Mutex<&'static str> = Mutex::new("");

/// Starts the handler thread. `stereoflow` calls this once at start-up.
pub fn install() {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM]) else {
        return; // without a handler the default action still ends the process
    };
    std::thread::spawn(move || {
        if let Some(sig) = signals.forever().next() {
            // Held until exit, so no writer can rename or register after this point.
            let files = IN_FLIGHT.lock().unwrap_or_else(|e| e.into_inner());
            for f in files.iter() {
                let _ = std::fs::remove_file(f);
            }
            let what = *WHAT.lock().unwrap_or_else(|e| e.into_inner());
            let name = if sig == SIGINT { "SIGINT" } else { "SIGTERM" };
            if what.is_empty() {
                eprintln!("interrupted ({name})");
            } else {
                eprintln!(
                    "interrupted ({name}): {} {what} written",
                    DONE.load(Ordering::SeqCst)
                );
            }
            std::process::exit(128 + sig);
        }
    });
}

/// Names what a run counts (e.g. "pair(s)") for the interruption message.
pub fn counting(what: &'static str) {
    *WHAT.lock().unwrap_or_else(|e| e.into_inner()) = what;
    DONE.store(0, Ordering::SeqCst);
}

/// One more item fully written.
pub fn done_one() {
    DONE.fetch_add(1, Ordering::SeqCst);
}

/// Runs `f` with the registry locked: used to create, register, rename and
/// unregister a temporary file as one step with respect to the handler.
pub fn with_registry<T>(f: impl FnOnce(&mut Vec<PathBuf>) -> T) -> T {
    let mut files = IN_FLIGHT.lock().unwrap_or_else(|e| e.into_inner());
    f(&mut files)
}
