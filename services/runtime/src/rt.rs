//! Real-time scheduling for the loop's processes (`[realtime]`, `up --realtime`): SCHED_FIFO,
//! CPU affinity and locked memory, so that the period holds when other work wants the CPUs; and
//! the lockstep graph's CPU affinity (`graph.lockstep_cpus`).
//!
//! Only the event-loop thread gets the priority: it is set with SCHED_RESET_ON_FORK, so the
//! threads a process starts later (the controller's retune design, iceoryx2's own) are normally
//! scheduled and cannot starve the loop. Lockstep never runs with it: its processes poll, and
//! polling at a real-time priority would starve everything else.

use althold_config::config::RealtimeConfig;
use althold_wire::graph::Role;
use anyhow::{Result, bail};
use rustix::io::Errno;
use rustix::mm::MlockAllFlags;
use rustix::thread::CpuSet;

/// The roles on the loop's path: the ones `[realtime]` schedules.
pub const REALTIME_ROLES: [Role; 4] = [Role::Plant, Role::Gateway, Role::Link, Role::Controller];

/// What failed, with what to do about it.
fn explain(what: &str, errno: Errno, needs: &str) -> anyhow::Error {
    let cause = std::io::Error::from(errno);
    if errno == Errno::PERM {
        anyhow::anyhow!("{what}: not permitted ({cause}); {needs}")
    } else {
        anyhow::anyhow!("{what}: {cause}")
    }
}

/// Pins the calling thread to `cpus`, as the config's `key` asks.
fn set_affinity(cpus: &[usize], key: &str) -> Result<()> {
    let mut set = CpuSet::new();
    for &c in cpus {
        if c >= CpuSet::MAX_CPU {
            bail!("{key}: CPU {c} is out of range");
        }
        set.set(c);
    }
    match rustix::thread::sched_setaffinity(None, &set) {
        Ok(()) => Ok(()),
        Err(Errno::INVAL) => {
            bail!("{key} = {cpus:?}: none of these CPUs is available to this process")
        }
        Err(e) => Err(explain(
            &format!("pinning to {key}"),
            e,
            "it needs CAP_SYS_NICE",
        )),
    }
}

/// The CPUs the calling thread may run on.
pub fn allowed_cpus() -> Vec<usize> {
    match rustix::thread::sched_getaffinity(None) {
        Ok(set) => (0..CpuSet::MAX_CPU).filter(|&c| set.is_set(c)).collect(),
        Err(_) => Vec::new(),
    }
}

/// `graph.lockstep_cpus` for the calling process of `role`: the loop's pollers (plant, link,
/// controller) go to `cpus`, the recorder to the CPUs it may use that are not among them (if
/// there are none, it stays where it was). Returns the CPUs it pinned to, if any.
pub fn pin_lockstep(role: Role, cpus: &[usize]) -> Result<Option<Vec<usize>>> {
    if cpus.is_empty() {
        return Ok(None);
    }
    let to = if crate::doorbell::POLLING_ROLES.contains(&role) {
        cpus.to_vec()
    } else if role == Role::Recorder {
        let others: Vec<usize> = allowed_cpus()
            .into_iter()
            .filter(|c| !cpus.contains(c))
            .collect();
        if others.is_empty() {
            return Ok(None);
        }
        others
    } else {
        return Ok(None);
    };
    set_affinity(&to, "graph.lockstep_cpus")?;
    Ok(Some(to))
}

/// Whether `graph.lockstep_cpus` can be had here (tried on a thread of its own): `up` checks
/// before it starts anything.
pub fn check_lockstep(cpus: &[usize]) -> Result<()> {
    if cpus.is_empty() {
        return Ok(());
    }
    let cpus = cpus.to_vec();
    std::thread::spawn(move || set_affinity(&cpus, "graph.lockstep_cpus"))
        .join()
        .map_err(|_| anyhow::anyhow!("the CPU check panicked"))?
}

/// SCHED_FIFO at `priority` for the calling thread (not inherited by threads it starts).
fn set_fifo(priority: u32) -> Result<()> {
    crate::sys::set_fifo(priority).map_err(|e| {
        explain(
            &format!("SCHED_FIFO priority {priority}"),
            e,
            &format!(
                "it needs CAP_SYS_NICE (run as root, or `setcap cap_sys_nice+ep` on the binary) \
                 or an RLIMIT_RTPRIO of at least {priority} (`ulimit -r`, limits.conf rtprio)"
            ),
        )
    })
}

fn lock_memory(flags: MlockAllFlags) -> Result<()> {
    rustix::mm::mlockall(flags).map_err(|e| {
        let needs = "it needs CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK (`ulimit -l`)";
        if e == Errno::NOMEM {
            anyhow::anyhow!("locking memory: RLIMIT_MEMLOCK is too small; {needs}")
        } else {
            explain("locking memory", e, needs)
        }
    })
}

/// Applies `cfg` to the calling process (its event-loop thread). An error says what was not
/// permitted and what would permit it.
pub fn apply(cfg: &RealtimeConfig) -> Result<()> {
    if !cfg.cpus.is_empty() {
        set_affinity(&cfg.cpus, "realtime.cpus")?;
    }
    if cfg.priority > 0 {
        set_fifo(cfg.priority)?;
    }
    if cfg.lock_memory {
        lock_memory(MlockAllFlags::CURRENT | MlockAllFlags::FUTURE)?;
    }
    Ok(())
}

/// Whether [`apply`] would succeed here, tried on a thread of its own (affinity and policy are
/// per thread) and with the memory lock undone: `up` checks before it starts anything.
pub fn check(cfg: &RealtimeConfig) -> Result<()> {
    let trial = cfg.clone();
    let tried = std::thread::spawn(move || -> Result<()> {
        if !trial.cpus.is_empty() {
            set_affinity(&trial.cpus, "realtime.cpus")?;
        }
        if trial.priority > 0 {
            set_fifo(trial.priority)?;
        }
        Ok(())
    })
    .join()
    .map_err(|_| anyhow::anyhow!("the real-time check panicked"))?;
    tried?;
    if cfg.lock_memory {
        lock_memory(MlockAllFlags::CURRENT)?;
        // Undoes the lock just taken; if that fails the check's process keeps it until it
        // exits, which it does right after the check.
        let _ = rustix::mm::munlockall();
    }
    Ok(())
}

/// The scheduling the calling thread has, for the log: (policy name, priority).
pub fn current() -> (&'static str, i32) {
    crate::sys::scheduling()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Nothing asked: nothing done. A priority out of range never reaches the kernel.
    #[test]
    fn off_is_a_no_op_and_bad_values_are_refused() {
        assert!(check(&RealtimeConfig::default()).is_ok());
        let bad = RealtimeConfig {
            priority: 100,
            ..RealtimeConfig::default()
        };
        assert!(bad.validate().is_err());
        let cpus = RealtimeConfig {
            cpus: vec![4096],
            ..RealtimeConfig::default()
        };
        assert!(cpus.validate().is_err());
    }
}
