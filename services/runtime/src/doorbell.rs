//! Lockstep's doorbells: a sender wakes a receiver in the kernel only when it may be asleep.
//!
//! In lockstep the plant, link and controller wait for their next sample by polling their
//! subscribers' shared memory, yielding the CPU between polls ([`crate::runtime`]); only a graph
//! that has been idle for `graph.lockstep_spin_us` blocks in its WaitSet. Every such process owns
//! one doorbell: an iceoryx2 blackboard (`lockstep/<role>/<id>/doorbell`, one `u64`, this process
//! its only writer) that says [`AWAKE`] while it polls and [`ASLEEP`] before it may block. A
//! sender ([`Bells`]) reads the doorbells of the roles the graph table says subscribe to its
//! service and notifies only if fewer of them say [`AWAKE`] than the event service has listeners
//! (a listener without a doorbell — an external node, an observer, a tool — always gets its
//! wake-up).
//!
//! Why no wake-up is lost (Dekker's pattern, both sides with a sequentially consistent fence):
//! the receiver clears its pending wake-ups, writes [`ASLEEP`], fences, and then checks its
//! subscribers once more before it blocks; the sender writes its sample, fences, and then reads
//! the doorbell. The two fences are ordered one way or the other: if the receiver's comes first,
//! the sender reads [`ASLEEP`] and notifies (after the receiver cleared, so the wake-up stays);
//! if the sender's comes first, the receiver's last check sees the sample and it does not block.
//! A stale [`ASLEEP`] costs one spurious wake-up, never a missed one.

use crate::error::{Error, Result};
use althold_wire::graph::Role;
use althold_wire::graph::ServiceSpec;
use core::sync::atomic::{Ordering, fence};
use iceoryx2::port::reader::EntryHandle;
use iceoryx2::port::writer::EntryHandleMut;
use iceoryx2::prelude::*;

/// The doorbell's value while its process polls: do not notify it.
pub const AWAKE: u64 = 0;
/// The doorbell's value when its process may block: notify it.
pub const ASLEEP: u64 = 1;

/// The roles that poll in lockstep and so own a doorbell.
pub const POLLING_ROLES: [Role; 3] = [Role::Plant, Role::Link, Role::Controller];

type Board = iceoryx2::service::port_factory::blackboard::PortFactory<ipc::Service, u64>;

/// The doorbell service of `role`'s process for drone `drone_id`.
pub fn service_name(role: Role, drone_id: u32) -> String {
    format!("lockstep/{}/{drone_id}/doorbell", role.name())
}

/// Senders that read it, at most: every service of a drone and the tools that look.
const MAX_READERS: usize = 32;

/// A polling process's own doorbell (it is the only writer).
pub struct Doorbell {
    entry: EntryHandleMut<ipc::Service, u64, u64>,
    _writer: iceoryx2::port::writer::Writer<ipc::Service, u64>,
    _board: Board,
}

impl Doorbell {
    /// Creates the doorbell of `role` for `drone_id`, saying [`ASLEEP`] until the process polls.
    pub fn create(node: &Node<ipc::Service>, role: Role, drone_id: u32) -> Result<Self> {
        let name = service_name(role, drone_id);
        let fail = |what: &str| format!("cannot {what} the doorbell {name:?}");
        let service_name: ServiceName = name
            .as_str()
            .try_into()
            .map_err(|e| Error::service(&name, fail("name"), e))?;
        let board = node
            .service_builder(&service_name)
            .blackboard_creator::<u64>()
            .max_readers(MAX_READERS)
            .max_nodes(MAX_READERS + 1)
            .add::<u64>(0, ASLEEP)
            .create()
            .map_err(|e| Error::service(&name, fail("create"), e))?;
        let writer = board
            .writer_builder()
            .create()
            .map_err(|e| Error::service(&name, fail("write"), e))?;
        let entry = writer
            .entry::<u64>(&0)
            .map_err(|e| Error::service(&name, fail("write"), e))?;
        Ok(Doorbell {
            entry,
            _writer: writer,
            _board: board,
        })
    }

    /// Says [`AWAKE`] or [`ASLEEP`]; [`ASLEEP`] is followed by the fence the protocol needs
    /// before the last check of the subscribers.
    pub fn set(&self, value: u64) {
        self.entry.update_with_copy(value);
        fence(Ordering::SeqCst);
    }
}

/// How often a sender retries opening a doorbell that is not there (a role that has not
/// started, or does not run in this graph).
const RETRY: std::time::Duration = std::time::Duration::from_millis(10);

/// A sender's view of the doorbells of its service's subscribers.
pub struct Bells {
    /// Per polling subscriber role: its doorbell service's name and, once open, its value.
    doors: Vec<(String, Option<Door>)>,
    next_try: std::time::Instant,
    opener: std::rc::Rc<Node<ipc::Service>>,
}

struct Door {
    entry: EntryHandle<ipc::Service, u64, u64>,
    _reader: iceoryx2::port::reader::Reader<ipc::Service, u64>,
    _board: Board,
}

impl Bells {
    /// The doorbells of the polling roles that subscribe to `spec` for drone `drone_id`, opened
    /// through `node` (now, or on a later send while they are missing); `None` when no polling
    /// role subscribes (then every sample notifies).
    pub fn for_service(
        node: &std::rc::Rc<Node<ipc::Service>>,
        spec: &ServiceSpec,
        drone_id: u32,
    ) -> Option<Bells> {
        let id = if spec.per_drone() { drone_id } else { 0 };
        let doors: Vec<_> = spec
            .subscribers
            .iter()
            .filter(|r| POLLING_ROLES.contains(r))
            .map(|&r| (service_name(r, id), None))
            .collect();
        if doors.is_empty() {
            return None;
        }
        let mut bells = Bells {
            doors,
            next_try: std::time::Instant::now(),
            opener: node.clone(),
        };
        bells.open_missing();
        Some(bells)
    }

    fn open_missing(&mut self) {
        for (name, door) in &mut self.doors {
            if door.is_none() {
                *door = crate::alloc_count::outside(|| open_door(&self.opener, name));
            }
        }
        self.next_try = std::time::Instant::now() + RETRY;
    }

    /// Whether `listeners` wake-up receivers are all known to be polling (so a notification is
    /// not needed). Call after the sample is written: this fences first.
    pub fn all_awake(&mut self, listeners: usize) -> bool {
        if self.doors.iter().any(|(_, d)| d.is_none()) && std::time::Instant::now() >= self.next_try
        {
            self.open_missing();
        }
        fence(Ordering::SeqCst);
        let awake = self
            .doors
            .iter()
            .filter(|(_, d)| d.as_ref().is_some_and(|d| *d.entry.get() == AWAKE))
            .count();
        awake >= listeners
    }
}

fn open_door(node: &Node<ipc::Service>, name: &str) -> Option<Door> {
    let service_name: ServiceName = name.try_into().ok()?;
    let board = node
        .service_builder(&service_name)
        .blackboard_opener::<u64>()
        .max_readers(MAX_READERS)
        .max_nodes(MAX_READERS + 1)
        .open()
        .ok()?;
    let reader = board.reader_builder().create().ok()?;
    let entry = reader.entry::<u64>(&0).ok()?;
    Some(Door {
        entry,
        _reader: reader,
        _board: board,
    })
}
