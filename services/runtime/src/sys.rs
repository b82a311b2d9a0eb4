//! The system calls althold makes that `rustix` does not wrap, and the one way to signal a
//! process. Every other system call goes through `rustix` (timerfd, clocks, affinity, mlockall,
//! prctl, poll, sysconf); this module is the only place with raw `libc` calls, each with its
//! SAFETY note.

use rustix::io::Errno;
pub use rustix::process::Signal;
use rustix::process::{Pid, kill_process, kill_process_group};

/// Sends `signal` to process `pid`. `Ok(false)`: it is already gone (ESRCH), which a caller
/// stopping a child takes as done; any other failure (EPERM, a pid that is not one) is an error.
pub fn signal(pid: u32, signal: Signal) -> std::io::Result<bool> {
    send(pid, |p| kill_process(p, signal))
}

/// Sends `signal` to every process of the process group `pgid` (a child started with
/// `process_group(0)` and what it started). As [`signal`].
pub fn signal_group(pgid: u32, signal: Signal) -> std::io::Result<bool> {
    send(pgid, |p| kill_process_group(p, signal))
}

fn send(pid: u32, kill: impl FnOnce(Pid) -> rustix::io::Result<()>) -> std::io::Result<bool> {
    let p = i32::try_from(pid)
        .ok()
        .and_then(Pid::from_raw)
        .ok_or_else(|| std::io::Error::other(format!("{pid} is not a process id")))?;
    match kill(p) {
        Ok(()) => Ok(true),
        Err(Errno::SRCH) => Ok(false),
        Err(e) => Err(e.into()),
    }
}

/// Signals `pid` as a stop that has a fallback (the caller waits for it, or kills it later):
/// a failure is logged, not returned.
pub fn signal_or_log(pid: u32, sig: Signal, what: &str) {
    if let Err(e) = signal(pid, sig) {
        tracing::warn!("cannot signal {what} (pid {pid}, {sig:?}): {e}");
    }
}

/// [`signal_group`], saying why in the log if it could not be sent (a group already gone is no
/// failure).
pub fn signal_group_or_log(pgid: u32, sig: Signal, what: &str) {
    if let Err(e) = signal_group(pgid, sig) {
        tracing::warn!("cannot signal {what} (process group {pgid}, {sig:?}): {e}");
    }
}

/// A signal's number, for the dispositions below.
fn raw(sig: Signal) -> libc::c_int {
    sig.as_raw()
}

/// Sets `sig`'s disposition to ignore (SIGXFSZ: a write past RLIMIT_FSIZE then fails with
/// EFBIG instead of killing the process).
pub fn ignore(sig: Signal) {
    // SAFETY: setting a signal's disposition to SIG_IGN has no preconditions.
    unsafe { libc::signal(raw(sig), libc::SIG_IGN) };
}

/// Restores `sig`'s default disposition (SIGPIPE for a CLI whose output is piped into `head`).
pub fn default_action(sig: Signal) {
    // SAFETY: restoring a signal's default disposition has no preconditions.
    unsafe { libc::signal(raw(sig), libc::SIG_DFL) };
}

/// Installs `handler` for `sig`; it must be async-signal-safe (store to an atomic, nothing
/// more).
pub fn on_signal(sig: Signal, handler: extern "C" fn(libc::c_int)) {
    // SAFETY: the caller's handler is async-signal-safe (this function's contract); the cast
    // is the C ABI's handler type.
    unsafe { libc::signal(raw(sig), handler as *const () as libc::sighandler_t) };
}

static HANGUP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn on_hangup(_: libc::c_int) {
    HANGUP.store(true, std::sync::atomic::Ordering::Relaxed);
}

/// From now on SIGHUP sets a flag ([`hung_up`]) instead of ending the process.
pub fn catch_hangup() {
    // The handler only stores to an atomic (async-signal-safe).
    on_signal(Signal::HUP, on_hangup);
}

/// Whether SIGHUP came since the last look (after [`catch_hangup`]); reading clears it.
pub fn hung_up() -> bool {
    HANGUP.swap(false, std::sync::atomic::Ordering::Relaxed)
}

/// Raises `sig` in this process (its handler, if any, runs before this returns).
pub fn raise(sig: Signal) {
    // SAFETY: raise(3) has no memory preconditions.
    unsafe { libc::raise(raw(sig)) };
}

/// SCHED_FIFO at `priority` for the calling thread, reset to normal in threads it starts
/// (SCHED_RESET_ON_FORK). rustix has no sched_setscheduler.
pub fn set_fifo(priority: u32) -> Result<(), Errno> {
    let param = libc::sched_param {
        sched_priority: priority as i32,
    };
    // SAFETY: a valid sched_param for the calling thread (pid 0).
    let rc = unsafe {
        libc::sched_setscheduler(0, libc::SCHED_FIFO | libc::SCHED_RESET_ON_FORK, &param)
    };
    if rc == 0 { Ok(()) } else { Err(last_errno()) }
}

/// The calling thread's scheduling policy's name and its priority.
pub fn scheduling() -> (&'static str, i32) {
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: plain queries of the calling thread, with a valid out-pointer.
    let policy = unsafe {
        let policy = libc::sched_getscheduler(0);
        libc::sched_getparam(0, &mut param);
        policy & !libc::SCHED_RESET_ON_FORK
    };
    let name = match policy {
        libc::SCHED_FIFO => "SCHED_FIFO",
        libc::SCHED_RR => "SCHED_RR",
        libc::SCHED_OTHER => "SCHED_OTHER",
        libc::SCHED_BATCH => "SCHED_BATCH",
        libc::SCHED_IDLE => "SCHED_IDLE",
        _ => "other",
    };
    (name, param.sched_priority)
}

fn last_errno() -> Errno {
    Errno::from_raw_os_error(std::io::Error::last_os_error().raw_os_error().unwrap_or(0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gone_process_is_reported_as_gone_and_a_bad_pid_as_an_error() {
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id();
        child.wait().unwrap();
        // Reaped: the pid is free (and not reused this quickly on a machine with a large
        // pid_max).
        assert!(!signal(pid, Signal::TERM).unwrap());
        assert!(signal(0, Signal::TERM).is_err());
        assert!(signal(u32::MAX, Signal::TERM).is_err());
        let mut child = std::process::Command::new("sleep")
            .arg("5")
            .spawn()
            .unwrap();
        assert!(signal(child.id(), Signal::KILL).unwrap());
        assert!(!child.wait().unwrap().success());
    }
}
