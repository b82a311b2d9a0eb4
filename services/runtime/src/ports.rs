//! The one way to open a service. The first process to create a service fixes its QoS in iceoryx2, so
//! every process opens every service here, with the same settings; each publish-subscribe service is
//! paired with an event service of the same name so that receivers can block in a WaitSet.

use crate::error::{Error, Result};
use core::fmt::Debug;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{DegradationAction, DegradationCause, DegradationInfo};
use iceoryx2::prelude::*;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};

use crate::alloc_count::outside;
use crate::doorbell::Bells;
use althold_wire::graph::Role;
use althold_wire::graph::{Part, Qos, QosClass, Topic, Wire};
use althold_wire::sample::Stamp;

pub use althold_wire::graph::{EVENT_ID_MAX, MAX_DRONES, MAX_PUBLISHERS, STATUS_MAX_PUBLISHERS};

/// What a publisher does when a subscriber's buffer is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Wait until the subscriber made room: nothing is lost (lockstep).
    Lossless,
    /// Drop the sample for that subscriber: the publisher never stalls (real time); gaps show in seq.
    NeverBlock,
}

impl Delivery {
    /// Lossless in lockstep, never blocking in real time.
    pub fn for_mode(lockstep: bool) -> Self {
        if lockstep {
            Delivery::Lossless
        } else {
            Delivery::NeverBlock
        }
    }
}

type PubSub<T> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, Stamp>;
pub(crate) type EventService = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// A publish-subscribe service with its paired event service.
pub struct Channel<T: Debug + ZeroCopySend + Copy + 'static> {
    name: String,
    /// Shared with its lossless publishers, which count the service's subscribers at each send.
    pubsub: Rc<PubSub<T>>,
    event: EventService,
    loaned: usize,
}

/// Opens (or creates, with the table's QoS) service `topic` of drone `id`.
///
/// ```
/// use althold_runtime::{node, ports};
/// use althold_wire::{graph::{self, Role}, sample::Measurement};
/// let graph_name = format!("doc-ports-{}", std::process::id());
/// let node = node::create(&graph_name, Role::Tool, 0)?;
/// let channel = ports::open(&node, graph::DRONE_MEASUREMENT, 0)?;
/// let rx = channel.subscriber()?;
/// let tx = channel.publisher(Role::Plant, ports::Delivery::NeverBlock)?;
/// tx.send(&Measurement { seq: 7, y_m: 1.0, ..Default::default() }, 0)?;
/// let mut got = Vec::new();
/// rx.drain(|stamp, m| got.push((stamp.pub_seq, m.seq)))?;
/// assert_eq!(got, [(0, 7)]);
/// drop((tx, rx, channel, node));
/// node::remove_graph_resources(&graph_name)?; // nothing of the graph is left behind
/// # Ok::<(), anyhow::Error>(())
/// ```
pub fn open<T: Wire>(node: &Node<ipc::Service>, topic: Topic<T>, id: u32) -> Result<Channel<T>> {
    open_for(node, topic, id, Part::Whole)
}

/// [`open`] for a process of graph part `part` (`[tunnel] part`): the drone part of a split graph
/// keeps less history ([`history_in`]). Every process of a part asks for the same, or the first
/// one's service refuses the others.
pub fn open_for<T: Wire>(
    node: &Node<ipc::Service>,
    topic: Topic<T>,
    id: u32,
    part: Part,
) -> Result<Channel<T>> {
    open_qos(
        node,
        &topic.name(id),
        history_in(part, topic.spec().qos.qos()),
    )
}

/// The history a drone part's publishers keep ([`history_in`]): less than the 64 frames the
/// Zenoh carrier's inbox holds per channel, so a restarted tunnel's history burst arrives whole
/// on the ground. 60 samples are 3.9 s at the paper's period.
pub const DRONE_PART_HISTORY: usize = 60;

/// `q` as graph part `part` opens it: the drone part of a split graph has no recorder (that is on
/// the ground, fed through the tunnel), so its history serves only a restarted tunnel, whose
/// burst of history must fit the carrier's inbox.
pub fn history_in(part: Part, mut q: Qos) -> Qos {
    if part == Part::Drone {
        q.history_size = q.history_size.min(DRONE_PART_HISTORY);
    }
    q
}

/// Opens a service that is not in the graph table (a benchmark's own), with QoS class `class`.
pub fn open_named<T: Debug + ZeroCopySend + Copy + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    class: QosClass,
) -> Result<Channel<T>> {
    open_qos(node, name, class.qos())
}

fn open_qos<T: Debug + ZeroCopySend + Copy + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    q: Qos,
) -> Result<Channel<T>> {
    let service_name: ServiceName = name
        .try_into()
        .map_err(|e| Error::service(name, format!("invalid service name {name:?}"), e))?;
    let pubsub = node
        .service_builder(&service_name)
        .publish_subscribe::<T>()
        .user_header::<Stamp>()
        .max_publishers(q.max_publishers)
        .max_subscribers(q.max_subscribers)
        .max_nodes(q.max_nodes)
        .subscriber_max_buffer_size(q.subscriber_max_buffer_size)
        .subscriber_max_borrowed_samples(q.subscriber_max_borrowed_samples)
        .history_size(q.history_size)
        .enable_safe_overflow(q.enable_safe_overflow)
        .open_or_create()
        .map_err(|e| Error::service(name, format!("cannot open service {name:?}"), e))?;
    let event = open_event(node, &service_name, &q)?;
    Ok(Channel {
        name: name.to_string(),
        pubsub: Rc::new(pubsub),
        event,
        loaned: q.publisher_max_loaned_samples,
    })
}

/// The event service paired with service `name` (publish-subscribe or request-response): the
/// same name, the QoS of its class.
pub(crate) fn open_event(
    node: &Node<ipc::Service>,
    name: &ServiceName,
    q: &althold_wire::graph::Qos,
) -> Result<EventService> {
    node.service_builder(name)
        .event()
        .event_id_max_value(q.event_id_max_value)
        .max_notifiers(q.max_notifiers)
        .max_listeners(q.max_listeners)
        .max_nodes(q.max_nodes)
        .open_or_create()
        .map_err(|e| {
            Error::service(
                name.as_str(),
                format!("cannot open event service {:?}", name.as_str()),
                e,
            )
        })
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Channel<T> {
    /// The service's full name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// A bare notifier of the service's wake-ups, for a process that moves its samples without
    /// publishing them itself (the tunnel).
    pub fn event_notifier(&self) -> Result<Notifier<ipc::Service>> {
        self.event
            .notifier_builder()
            .create()
            .map_err(|e| Error::service(&self.name, format!("cannot notify on {:?}", self.name), e))
    }

    /// A bare listener on the service's wake-ups, for a process that moves its samples without
    /// taking them itself (the tunnel).
    pub fn event_listener(&self) -> Result<Listener<ipc::Service>> {
        self.event
            .listener_builder()
            .create()
            .map_err(|e| Error::service(&self.name, format!("cannot listen on {:?}", self.name), e))
    }

    /// A publisher stamping its samples as `role`, with `delivery`'s backpressure. One that
    /// iceoryx2 could not connect to every subscriber is made again ([`CONNECT_ATTEMPTS`]):
    /// iceoryx2 would not try that connection again before a port of the service comes or goes.
    /// A lossless one that never connects is an error; one that never blocks goes on without
    /// that subscriber, said in the log (real time: the subscriber may be a dead process's).
    pub fn publisher(&self, role: Role, delivery: Delivery) -> Result<Tx<T>> {
        let strategy = match delivery {
            Delivery::Lossless => BackpressureStrategy::RetryUntilDelivered,
            Delivery::NeverBlock => BackpressureStrategy::DiscardData,
        };
        let mut attempts = 0;
        let publisher = loop {
            attempts += 1;
            let faults = Degradations::new(&self.name, Port::Publisher);
            let publisher = self
                .pubsub
                .publisher_builder()
                .backpressure_strategy(strategy)
                .max_loaned_samples(self.loaned)
                .set_degradation_handler(faults.handler())
                .create()
                .map_err(|e| {
                    Error::service(
                        &self.name,
                        format!("cannot create publisher on {:?}", self.name),
                        e,
                    )
                })?;
            let failed = faults.count();
            if failed == 0 {
                break publisher;
            }
            if attempts == CONNECT_ATTEMPTS {
                if delivery == Delivery::Lossless {
                    return Err(Error::Unconnected {
                        service: self.name.clone(),
                        failed,
                        attempts,
                    });
                }
                tracing::warn!(
                    "{}: going on with a publisher that does not reach every subscriber",
                    self.name
                );
                break publisher;
            }
            drop(publisher);
            std::thread::sleep(CONNECT_RETRY);
        };
        if attempts > 1 {
            tracing::info!(
                "{}: publisher connected to every subscriber at attempt {attempts}",
                self.name
            );
        }
        let notifier = self.event.notifier_builder().create().map_err(|e| {
            Error::service(
                &self.name,
                format!("cannot create notifier on {:?}", self.name),
                e,
            )
        })?;
        Ok(Tx {
            publisher: Rc::new(publisher),
            notifier,
            role,
            name: self.name.clone(),
            sent: core::cell::Cell::new(0),
            doorbells: None,
            lossless: (delivery == Delivery::Lossless).then(|| self.pubsub.clone()),
            missed: core::cell::Cell::new(0),
        })
    }

    /// [`Self::publisher`] for a sender in a polling lockstep graph: it notifies only when a
    /// receiver may be asleep ([`crate::doorbell`]).
    pub fn into_publisher_with_doorbells(
        self,
        role: Role,
        delivery: Delivery,
        bells: Bells,
    ) -> Result<Tx<T>> {
        let mut tx = self.publisher(role, delivery)?;
        tx.doorbells = Some(Doorbells {
            bells: core::cell::RefCell::new(bells),
            event: self.event,
        });
        Ok(tx)
    }

    /// A subscriber with a listener, for a reader that waits in a WaitSet. It gets no history:
    /// only what is published from now on (a restarted controller must not act on old samples).
    pub fn subscriber(&self) -> Result<Rx<T>> {
        let mut rx = self.subscriber_polled()?;
        rx.listener = Some(self.event.listener_builder().create().map_err(|e| {
            Error::service(
                &self.name,
                format!("cannot create listener on {:?}", self.name),
                e,
            )
        })?);
        Ok(rx)
    }

    /// A subscriber without a listener, for a reader that polls on its own schedule: publishers
    /// then send it no wake-up at all (each wake-up is a syscall on both sides). No history.
    pub fn subscriber_polled(&self) -> Result<Rx<T>> {
        self.subscriber_polled_with_history(0)
    }

    /// [`Self::subscriber_polled`] that first receives the last samples each live publisher
    /// still holds (at most the service's `history_size`, [`althold_wire::graph::Qos`]), delivered when
    /// the publisher next sends or updates its connections ([`Tx::reconnect`]). The recorder
    /// asks for all of it: a restarted recorder gets what was published while it was down.
    pub fn subscriber_with_history(&self) -> Result<Rx<T>> {
        self.subscriber_polled_with_history(self.pubsub.static_config().history_size())
    }

    fn subscriber_polled_with_history(&self, history: usize) -> Result<Rx<T>> {
        let faults = Degradations::new(&self.name, Port::Subscriber);
        let subscriber = self
            .pubsub
            .subscriber_builder()
            .history_request(history)
            .set_degradation_handler(faults.handler())
            .create()
            .map_err(|e| {
                Error::service(
                    &self.name,
                    format!("cannot create subscriber on {:?}", self.name),
                    e,
                )
            })?;
        Ok(Rx {
            subscriber,
            listener: None,
            name: self.name.clone(),
            loop_clears_wakeups: core::cell::Cell::new(false),
            faults,
        })
    }

    /// Subscribers connected now.
    pub fn subscriber_count(&self) -> usize {
        self.pubsub.dynamic_config().number_of_subscribers()
    }
}

/// Sending end: publishes a sample with its [`Stamp`] and wakes the receivers.
pub struct Tx<T: Debug + ZeroCopySend + Copy + 'static> {
    publisher: Rc<Publisher<ipc::Service, T, Stamp>>,
    notifier: Notifier<ipc::Service>,
    role: Role,
    name: String,
    sent: core::cell::Cell<u64>,
    doorbells: Option<Doorbells>,
    /// A lossless publisher's service: every sample must reach every subscriber listed when it
    /// is sent, and one that does not is said ([`Tx::publish`]).
    lossless: Option<Rc<PubSub<T>>>,
    /// Samples that reached fewer subscribers than the service listed.
    missed: core::cell::Cell<u64>,
}

/// The doorbells a lockstep sender reads before it notifies, and the listeners to compare with.
struct Doorbells {
    bells: core::cell::RefCell<Bells>,
    event: EventService,
}

/// A publisher's connections, to update without sending: see [`Tx::reconnect`].
#[derive(Clone)]
pub struct Reconnect(Rc<dyn UpdateConnections>);

impl Reconnect {
    /// Connects subscribers that arrived since the publisher last sent, and delivers them its
    /// history. A failure (a subscriber gone meanwhile) is retried at the next call.
    pub fn update(&self) {
        let _ = outside(|| self.0.update_connections());
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Tx<T> {
    /// Its connections, for a process to update them periodically: a publisher delivers its
    /// history to a new subscriber only when it sends or updates its connections, and one that
    /// sends rarely (events, the reference) would otherwise keep a restarted recorder waiting
    /// until its next sample, or the end of the run.
    pub fn reconnect(&self) -> Reconnect {
        Reconnect(self.publisher.clone())
    }

    /// Samples sent so far.
    pub fn sent(&self) -> u64 {
        self.sent.get()
    }

    /// Publishes `payload` (copied bit for bit) stamped with graph time `sent_ns`, and wakes the
    /// receivers that may be asleep.
    pub fn send(&self, payload: &T, sent_ns: u64) -> Result<()> {
        self.publish(payload, sent_ns)?;
        if let Some(d) = &self.doorbells {
            let listeners = d.event.dynamic_config().number_of_listeners();
            if d.bells.borrow_mut().all_awake(listeners) {
                return Ok(());
            }
        }
        outside(|| self.notifier.notify()).map_err(|e| {
            Error::service(&self.name, format!("cannot notify on {:?}", self.name), e)
        })?;
        Ok(())
    }

    /// Publishes without waking the receivers: for samples nobody waits on (periodic heartbeats,
    /// which readers poll), so they cost no wake-up in every process that reads them.
    pub fn send_quiet(&self, payload: &T, sent_ns: u64) -> Result<()> {
        self.publish(payload, sent_ns)
    }

    fn publish(&self, payload: &T, sent_ns: u64) -> Result<()> {
        let stamp = Stamp {
            sent_ns,
            pub_seq: self.sent.get(),
            role: self.role as u32,
            _reserved: 0,
        };
        // Counted before the send: a subscriber that comes meanwhile is not missed if it gets
        // nothing. One that leaves meanwhile is (an observer closed during a lockstep run).
        let listed = self
            .lossless
            .as_ref()
            .map(|s| s.dynamic_config().number_of_subscribers());
        let reached = outside(|| {
            let mut sample = self.publisher.loan_uninit().map_err(|e| {
                Error::service(
                    &self.name,
                    format!("cannot loan a sample on {:?}", self.name),
                    e,
                )
            })?;
            *sample.user_header_mut() = stamp;
            sample.write_payload(*payload).send().map_err(|e| {
                Error::service(&self.name, format!("cannot send on {:?}", self.name), e)
            })
        })?;
        if let Some(listed) = listed
            && reached < listed
        {
            let missed = self.missed.get() + 1;
            self.missed.set(missed);
            if missed <= 3 || missed.is_power_of_two() {
                tracing::error!(
                    "{}: sample {} reached {reached} of the service's {listed} subscribers ({missed} \
                     such sample(s) so far): a subscriber is not connected, or left as it was sent",
                    self.name,
                    stamp.pub_seq
                );
            }
        }
        self.sent.set(self.sent.get() + 1);
        Ok(())
    }

    /// Samples that reached fewer subscribers than the service listed just before they were
    /// sent (lossless publishers only: a subscriber that could not be connected, or one that
    /// left as the sample went out). Each is said in the log.
    pub fn missed(&self) -> u64 {
        self.missed.get()
    }
}

/// How many times [`Channel::publisher`] makes a publisher that iceoryx2 could not connect to
/// every subscriber, and how long it waits between two attempts.
pub const CONNECT_ATTEMPTS: u32 = 5;
const CONNECT_RETRY: core::time::Duration = core::time::Duration::from_millis(20);

/// Which end of a connection a [`Degradations`] speaks for.
#[derive(Debug, Clone, Copy)]
enum Port {
    Publisher,
    Subscriber,
}

/// The connections iceoryx2 could not make, or found corrupted, for one port: counted, and said
/// with the service's name (iceoryx2's own warning names ports by number only). iceoryx2 0.10
/// tries a failed connection again only when a port of the other side comes or goes (its
/// `update_connections` acts on a change of the port list), so one that fails as a lockstep run
/// starts costs that subscriber every sample of the run.
struct Degradations(Arc<DegradationLog>);

struct DegradationLog {
    service: String,
    port: Port,
    count: AtomicU32,
}

impl Degradations {
    fn new(service: &str, port: Port) -> Self {
        Self(Arc::new(DegradationLog {
            service: service.to_string(),
            port,
            count: AtomicU32::new(0),
        }))
    }

    fn count(&self) -> u32 {
        self.0.count.load(Ordering::Relaxed)
    }

    fn handler(
        &self,
    ) -> impl Fn(DegradationCause, &DegradationInfo) -> DegradationAction + Send + 'static {
        let log = self.0.clone();
        move |cause, info| {
            let n = log.count.fetch_add(1, Ordering::Relaxed) + 1;
            // A corrupted connection is met at every send: said the first times, then rarely.
            if n <= 3 || n.is_power_of_two() {
                let (this, other, id) = match log.port {
                    Port::Publisher => ("publisher", "subscriber", info.receiver_port_id),
                    Port::Subscriber => ("subscriber", "publisher", info.sender_port_id),
                };
                let service = &log.service;
                match cause {
                    DegradationCause::FailedToEstablishConnection => tracing::warn!(
                        "{service}: iceoryx2 could not connect this {this} to {other} {id:x} \
                         ({n} failure(s) so far); no sample passes between the two until a port of \
                         the service comes or goes"
                    ),
                    DegradationCause::ConnectionCorrupted => tracing::error!(
                        "{service}: the connection of this {this} to {other} {id:x} is corrupted \
                         ({n} time(s) so far); a sample did not pass"
                    ),
                }
            }
            DegradationAction::Ignore
        }
    }
}

/// A subscriber a polling loop can probe, whatever its payload type.
pub trait Polled {
    /// Whether a sample is queued ([`Rx::has_samples`]).
    fn has_samples(&self) -> Result<bool>;
    /// Consumes the pending wake-ups ([`Rx::clear_wakeups`]).
    fn clear_wakeups(&self) -> Result<()>;
    /// From now on a polling loop consumes its wake-ups ([`Rx::drain`] leaves them).
    fn polled_by_loop(&self);
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Polled for Rx<T> {
    fn has_samples(&self) -> Result<bool> {
        Rx::has_samples(self)
    }
    fn clear_wakeups(&self) -> Result<()> {
        Rx::clear_wakeups(self)
    }
    fn polled_by_loop(&self) {
        self.loop_clears_wakeups.set(true);
    }
}

/// Receiving end: a subscriber and the listener to attach to a WaitSet.
pub struct Rx<T: Debug + ZeroCopySend + Copy + 'static> {
    subscriber: Subscriber<ipc::Service, T, Stamp>,
    listener: Option<Listener<ipc::Service>>,
    name: String,
    /// A polling lockstep loop consumes this subscriber's wake-ups itself, once, before it
    /// blocks ([`Polled::polled_by_loop`]).
    loop_clears_wakeups: core::cell::Cell<bool>,
    /// The connections to publishers iceoryx2 could not make for it.
    faults: Degradations,
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Rx<T> {
    /// How often iceoryx2 could not connect it to a publisher, or found a connection corrupted
    /// (each said in the log): the samples of such a publisher do not reach it.
    pub fn failed_connections(&self) -> u32 {
        self.faults.count()
    }

    /// The listener to attach to a WaitSet; an error for a subscriber opened for polling.
    pub fn listener(&self) -> Result<&Listener<ipc::Service>> {
        self.listener.as_ref().ok_or_else(|| {
            Error::Misuse(format!(
                "the subscriber on {:?} polls: it has no listener",
                self.name
            ))
        })
    }

    /// Consumes pending wake-ups, then hands every queued sample to `f` in arrival order.
    /// Wake-ups are consumed first so a sample that arrives meanwhile still leaves one behind.
    /// In a polling lockstep loop the loop consumes them, once, before it blocks
    /// ([`crate::runtime`]): a wake-up read per sample would be a syscall per sample.
    pub fn drain(&self, mut f: impl FnMut(Stamp, T)) -> Result<usize> {
        self.try_drain(|stamp, payload| {
            f(stamp, payload);
            Ok::<(), Error>(())
        })
    }

    /// [`Self::drain`] with a handler that may fail: the first error stops the drain and is
    /// returned (what is still queued stays queued), so a task's error is never smuggled out of
    /// the closure.
    pub fn try_drain<E: From<Error>>(
        &self,
        mut f: impl FnMut(Stamp, T) -> core::result::Result<(), E>,
    ) -> core::result::Result<usize, E> {
        if !self.loop_clears_wakeups.get() {
            self.clear_wakeups()?;
        }
        let mut n = 0;
        while let Some((stamp, payload)) = outside(|| {
            self.subscriber
                .receive()
                .map(|s| s.map(|s| (*s.user_header(), *s.payload())))
        })
        .map_err(|e| Error::service(&self.name, format!("cannot receive on {:?}", self.name), e))?
        {
            f(stamp, payload)?;
            n += 1;
        }
        Ok(n)
    }

    /// Consumes the pending wake-ups of its listener (none: nothing to do).
    pub fn clear_wakeups(&self) -> Result<()> {
        if let Some(listener) = &self.listener {
            outside(|| listener.try_wait(|_| {})).map_err(|e| {
                Error::service(
                    &self.name,
                    format!("cannot read events on {:?}", self.name),
                    e,
                )
            })?;
        }
        Ok(())
    }

    /// Whether a sample is queued: a read of shared memory, no syscall.
    pub fn has_samples(&self) -> Result<bool> {
        outside(|| self.subscriber.has_samples()).map_err(|e| {
            Error::service(&self.name, format!("cannot receive on {:?}", self.name), e)
        })
    }

    /// Takes the next queued sample without touching the wake-ups.
    pub fn next(&self) -> Result<Option<(Stamp, T)>> {
        Ok(self
            .subscriber
            .receive()
            .map_err(|e| {
                Error::service(&self.name, format!("cannot receive on {:?}", self.name), e)
            })?
            .map(|s| (*s.user_header(), *s.payload())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::node;
    use althold_wire::graph;
    use althold_wire::sample::Measurement;

    /// A connection iceoryx2 cannot make (here: a subscriber that comes after the publisher's
    /// data segment is gone) is counted, and said with the service's name, not lost in silence;
    /// a lossless publisher whose samples reach every subscriber listed misses none.
    #[test]
    fn a_connection_iceoryx2_cannot_make_is_counted() {
        let graph_name = format!("tports{}", std::process::id());
        let node = node::create(&graph_name, Role::Tool, 0).unwrap();
        let channel = open(&node, graph::DRONE_MEASUREMENT, 0).unwrap();
        let first = channel.subscriber_polled().unwrap();
        let tx = channel.publisher(Role::Plant, Delivery::Lossless).unwrap();
        tx.send(&Measurement::default(), 0).unwrap();
        assert_eq!(first.drain(|_, _| ()).unwrap(), 1);
        assert_eq!((tx.missed(), first.failed_connections()), (0, 0));
        let prefix = althold_wire::iceoryx::prefix(&graph_name);
        let segments: Vec<_> = std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(&prefix) && n.ends_with(".data"))
            .collect();
        assert_eq!(
            segments.len(),
            1,
            "the publisher's data segment: {segments:?}"
        );
        std::fs::remove_file(format!("/dev/shm/{}", segments[0])).unwrap();
        let late = channel.subscriber_polled().unwrap();
        tx.send(&Measurement::default(), 1).unwrap();
        assert_eq!(late.drain(|_, _| ()).unwrap(), 0);
        assert!(late.failed_connections() > 0, "the failure was not counted");
        assert_eq!(first.drain(|_, _| ()).unwrap(), 1);
        assert_eq!(tx.missed(), 0);
        drop((tx, first, late, channel, node));
        node::remove_graph_resources(&graph_name).unwrap();
    }

    /// A subscriber whose connection the publisher cannot open (here: made unreadable to it) is
    /// still listed by the service: a lossless publisher's sample that does not reach it is
    /// counted as missed, and said.
    #[test]
    fn a_lossless_sample_that_misses_a_listed_subscriber_is_counted() {
        let graph_name = format!("tportsmiss{}", std::process::id());
        let node = node::create(&graph_name, Role::Tool, 0).unwrap();
        let channel = open(&node, graph::DRONE_MEASUREMENT, 0).unwrap();
        let tx = channel.publisher(Role::Plant, Delivery::Lossless).unwrap();
        let rx = channel.subscriber_polled().unwrap();
        let name = iceoryx2::testing::connection_name(
            tx.publisher.id().value(),
            rx.subscriber.id().value(),
        );
        let name = String::from_utf8_lossy(name.as_bytes()).into_owned();
        let files: Vec<_> = std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.to_string_lossy().contains(&name))
            .collect();
        assert_eq!(
            files.len(),
            1,
            "the subscriber's side of the connection: {files:?}"
        );
        use std::os::unix::fs::PermissionsExt;
        let unreadable = std::fs::Permissions::from_mode(0o200);
        std::fs::set_permissions(&files[0], unreadable).unwrap();
        tx.send(&Measurement::default(), 0).unwrap();
        assert_eq!(
            tx.missed(),
            1,
            "the sample reached no subscriber, and was not counted"
        );
        assert_eq!(rx.drain(|_, _| ()).unwrap(), 0);
        drop((tx, rx, channel, node));
        node::remove_graph_resources(&graph_name).unwrap();
    }
}
