//! The graph clock. In real time, graph time is CLOCK_MONOTONIC in ns (shared by every process on the
//! machine); in lockstep it is simulated: the plant's tick k is at k·Ts and every other process takes
//! its time from the stamps of the samples it receives.

use anyhow::{Context, Result, bail};
use iceoryx2::prelude::{FileDescriptor, FileDescriptorBased, SynchronousMultiplexing};

/// CLOCK_MONOTONIC in nanoseconds.
pub fn monotonic_ns() -> u64 {
    let ts = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// A timerfd armed on absolute CLOCK_MONOTONIC deadlines, attachable to an iceoryx2 WaitSet.
/// The WaitSet's own timeouts go through epoll and round up to whole milliseconds; this one fires
/// at the deadline to the microsecond, and absolute deadlines never drift.
#[derive(Debug)]
pub struct DeadlineTimer {
    fd: FileDescriptor,
}

impl DeadlineTimer {
    /// A disarmed timer.
    pub fn new() -> Result<Self> {
        use rustix::fd::IntoRawFd;
        use rustix::time::{TimerfdClockId, TimerfdFlags, timerfd_create};
        let owned = timerfd_create(
            TimerfdClockId::Monotonic,
            TimerfdFlags::NONBLOCK | TimerfdFlags::CLOEXEC,
        )
        .context("timerfd_create failed")?;
        // iceoryx2's WaitSet attaches its own fd type, which takes the fd over (and closes it).
        let Some(fd) = FileDescriptor::new(owned.into_raw_fd()) else {
            bail!("timerfd_create returned a descriptor iceoryx2 does not take");
        };
        Ok(Self { fd })
    }

    /// Fires once at monotonic time `deadline_ns` (immediately if it is in the past).
    pub fn arm_at(&self, deadline_ns: u64) -> Result<()> {
        // A zero it_value disarms the timer, so the earliest deadline we arm is 1 ns.
        let deadline_ns = deadline_ns.max(1);
        self.set(deadline_ns)
    }

    /// Stops it: no event until armed again.
    pub fn disarm(&self) -> Result<()> {
        self.set(0)
    }

    fn set(&self, deadline_ns: u64) -> Result<()> {
        use rustix::time::{Itimerspec, TimerfdTimerFlags, Timespec, timerfd_settime};
        let spec = Itimerspec {
            it_interval: Timespec {
                tv_sec: 0,
                tv_nsec: 0,
            },
            it_value: Timespec {
                tv_sec: (deadline_ns / 1_000_000_000) as i64,
                tv_nsec: (deadline_ns % 1_000_000_000) as _,
            },
        };
        timerfd_settime(self.borrowed(), TimerfdTimerFlags::ABSTIME, &spec)
            .context("timerfd_settime failed")?;
        Ok(())
    }

    /// Consumes the expiration so the fd stops being readable; true if the timer had fired.
    pub fn clear(&self) -> bool {
        let mut buf = [0u8; 8];
        matches!(rustix::io::read(self.borrowed(), &mut buf), Ok(8))
    }

    fn borrowed(&self) -> rustix::fd::BorrowedFd<'_> {
        // SAFETY: `self.fd` owns the descriptor and keeps it open for as long as the borrow,
        // which cannot outlive `self`.
        unsafe { rustix::fd::BorrowedFd::borrow_raw(self.fd.native_handle()) }
    }
}

impl FileDescriptorBased for DeadlineTimer {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}
impl SynchronousMultiplexing for DeadlineTimer {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timer_fires_at_absolute_deadline() {
        let t = DeadlineTimer::new().unwrap();
        let deadline = monotonic_ns() + 2_000_000;
        t.arm_at(deadline).unwrap();
        assert!(!t.clear(), "must not fire early");
        while monotonic_ns() < deadline + 200_000 {}
        assert!(t.clear(), "must have fired after the deadline");
    }
}
