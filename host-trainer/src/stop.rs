//! Stop requests: a signal (Slurm's warning before the time limit, a scheduler's or a sweep pool's
//! SIGTERM) asks the process to stop at its next safe point instead of dying where it stands.
//!
//! The request is one process-wide counter, because a signal is process-wide: the handler only
//! increments it (async-signal-safe), and the code that can stop cleanly polls [`requested`]
//! (`train` checks it once per environment step and stops at the next episode end with a
//! checkpoint). This module never decides what stopping means.
use std::sync::atomic::{AtomicUsize, Ordering};

static REQUESTS: AtomicUsize = AtomicUsize::new(0);

extern "C" fn on_signal(_: libc::c_int) {
    REQUESTS.fetch_add(1, Ordering::SeqCst);
}

/// Makes each of `signals` a stop request instead of its default action.
pub fn on_signals(signals: &[libc::c_int]) -> std::io::Result<()> {
    for &signal in signals {
        // SAFETY: installs a handler that only touches an atomic, which is async-signal-safe;
        // the sigaction struct is fully initialised (zeroed, then the handler and mask set).
        let installed = unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
            action.sa_flags = libc::SA_RESTART;
            libc::sigemptyset(&mut action.sa_mask);
            libc::sigaction(signal, &action, std::ptr::null_mut())
        };
        if installed != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

/// Whether a stop was requested since the process started.
pub fn requested() -> bool {
    requests() > 0
}

/// How many stop requests arrived (a second Ctrl-C may mean "now").
pub fn requests() -> usize {
    REQUESTS.load(Ordering::SeqCst)
}
