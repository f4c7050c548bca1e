//! Graceful stop on SIGINT, SIGTERM and SIGUSR1 (Slurm's `--signal`): the handlers only record which
//! signal arrived; the run loop sees it after the current step, writes a checkpoint and exits with the
//! "interrupted" code. Phases that cannot checkpoint mid-way poll [`check`] and stop at once. A second SIGINT while stopping ends the process at once (exit 130). Uses
//! signal-hook, so this crate itself needs no `unsafe`.

use std::sync::Arc;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use signal_hook::consts::{SIGINT, SIGTERM, SIGUSR1};

use crate::error::{Error, Result};

/// Exit status after a second SIGINT (128 + SIGINT, the shell's convention).
const EXIT_SECOND_SIGINT: i32 = 130;

struct Flags {
    /// The number of the latest signal received (0: none).
    which: AtomicUsize,
    /// Set once any handled signal arrived; arms the immediate exit on a second SIGINT.
    any: Arc<AtomicBool>,
}

static FLAGS: OnceLock<std::result::Result<&'static Flags, String>> = OnceLock::new();

/// A handle on the process-wide stop flags; cheap to clone.
#[derive(Clone, Copy)]
pub struct Signals {
    flags: &'static Flags,
}

impl Signals {
    /// Installs the handlers (once per process) and returns the handle.
    pub fn install() -> Result<Self> {
        let flags = FLAGS.get_or_init(|| {
            let flags: &'static Flags =
                Box::leak(Box::new(Flags { which: AtomicUsize::new(0), any: Arc::new(AtomicBool::new(false)) }));
            register(flags).map(|()| flags).map_err(|e| e.to_string())
        });
        match flags {
            Ok(flags) => Ok(Self { flags }),
            Err(e) => Err(Error::Input(format!("cannot install signal handlers: {e}"))),
        }
    }

    /// The name of the stop signal received (the latest, if several), if any.
    pub fn pending(&self) -> Option<&'static str> {
        if !self.flags.any.load(Ordering::SeqCst) {
            return None;
        }
        Some(match self.flags.which.load(Ordering::SeqCst) as i32 {
            SIGINT => "SIGINT",
            SIGTERM => "SIGTERM",
            SIGUSR1 => "SIGUSR1",
            _ => "a stop signal",
        })
    }
}

/// For a phase that cannot checkpoint mid-way: fails with [`Error::Stopped`] naming `phase` once a
/// stop signal arrived. One atomic load, so a loop may call it every iteration; call it at least once
/// per second of work (the stop latency users are promised). Installs the handlers on first use.
pub fn check(phase: impl FnOnce() -> String) -> Result<()> {
    match Signals::install()?.pending() {
        Some(signal) => Err(Error::Stopped { signal: signal.to_string(), phase: phase(), last_checkpoint: None }),
        None => Ok(()),
    }
}

fn register(flags: &'static Flags) -> std::io::Result<()> {
    // Order matters: the shutdown action runs before the flag is set, so only a *second* SIGINT exits.
    signal_hook::flag::register_conditional_shutdown(SIGINT, EXIT_SECOND_SIGINT, Arc::clone(&flags.any))?;
    for sig in [SIGINT, SIGTERM, SIGUSR1] {
        let which: &'static AtomicUsize = &flags.which;
        signal_hook::flag::register_usize(sig, which, sig as usize)?;
        signal_hook::flag::register(sig, Arc::clone(&flags.any))?;
    }
    Ok(())
}
