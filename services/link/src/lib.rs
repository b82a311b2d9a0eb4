//! The link: relays measurements (downlink, drone → ground) and commands (uplink, ground → drone),
//! each direction with its own delay in graph time. The paper's transport delay lives here.
//!
//! - [`DelayLine`]: the pure per-direction queue (no I/O); a sample entering at t leaves at t + delay.
//! - [`node`]: the link process.

pub mod node;

use std::collections::VecDeque;

/// A fixed-delay FIFO in graph time. Pre-sized, so pushing does not allocate in steady state.
#[derive(Debug, Clone)]
pub struct DelayLine<T> {
    delay_ns: u64,
    queue: VecDeque<(u64, T)>,
}

impl<T> DelayLine<T> {
    pub fn new(delay_ns: u64) -> Self {
        Self {
            delay_ns,
            queue: VecDeque::with_capacity(1024),
        }
    }

    pub fn delay_ns(&self) -> u64 {
        self.delay_ns
    }

    /// Enqueues `item`, which entered the link at graph time `entered_ns`.
    pub fn push(&mut self, entered_ns: u64, item: T) {
        self.queue
            .push_back((entered_ns.saturating_add(self.delay_ns), item));
    }

    /// The next item due at or before `now_ns`, with its due time.
    pub fn pop_due(&mut self, now_ns: u64) -> Option<(u64, T)> {
        match self.queue.front() {
            Some((due, _)) if *due <= now_ns => self.queue.pop_front(),
            _ => None,
        }
    }

    /// When the next item is due.
    pub fn next_due(&self) -> Option<u64> {
        self.queue.front().map(|(due, _)| *due)
    }

    pub fn len(&self) -> usize {
        self.queue.len()
    }

    pub fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn releases_after_the_delay_in_order() {
        let mut d = DelayLine::new(100);
        d.push(0, 'a');
        d.push(10, 'b');
        assert_eq!(d.pop_due(99), None);
        assert_eq!(d.next_due(), Some(100));
        assert_eq!(d.pop_due(100), Some((100, 'a')));
        assert_eq!(d.pop_due(105), None);
        assert_eq!(d.pop_due(500), Some((110, 'b')));
        assert!(d.is_empty());
    }

    #[test]
    fn zero_delay_is_immediate() {
        let mut d = DelayLine::new(0);
        d.push(42, 1);
        assert_eq!(d.pop_due(42), Some((42, 1)));
    }
}
