//! The one way to open a service. The first process to create a service fixes its QoS in iceoryx2, so
//! every process opens every service here, with the same settings; each publish-subscribe service is
//! paired with an event service of the same name so that receivers can block in a WaitSet.

use anyhow::{Context, Result, anyhow};
use core::fmt::Debug;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::alloc_count::outside;
use crate::sample::{Role, Stamp};

/// Samples a subscriber can hold before the publisher applies backpressure. At Ts = 65 ms this is
/// over a minute of backlog per subscriber (the real-time recorder reads every 20 ms); in lockstep,
/// a full buffer blocks the publisher instead of losing the sample. It also sizes each publisher's
/// shared-memory pool (max subscribers × buffer samples), which every reader maps.
pub const SUBSCRIBER_BUFFER: usize = 1024;
/// Per service: the drone side, the link, the controller, tools (CLI, tests), and spares.
pub const MAX_PUBLISHERS: usize = 8;
/// Per service: the link or controller, the recorder, tools, and spares.
pub const MAX_SUBSCRIBERS: usize = 8;
/// Per service, including the launcher and CLI tools that look at it.
pub const MAX_NODES: usize = 16;
/// Most drones one graph carries (`althold up --drones N`): sizes the graph-wide services.
pub const MAX_DRONES: usize = 128;
/// The graph-wide services (status, supervision): every process of every drone publishes there
/// (plant, link, controller per drone, the recorder, the launcher, tools).
pub const STATUS_MAX_PUBLISHERS: usize = 3 * MAX_DRONES + 16;
/// Status subscribers: the launcher, the recorder, tools (`status`, the recorder bench's load
/// generator), and any drone-side process started by hand with `--wait-for`.
pub const STATUS_MAX_SUBSCRIBERS: usize = MAX_DRONES + 8;
/// Heartbeats are small and periodic (5 Hz per process); readers drain them every few ms, so a
/// short buffer suffices, and it keeps the many publisher-subscriber connections cheap.
pub const STATUS_BUFFER: usize = 64;

/// Highest event id on our event services: we notify with the default id (0) only. iceoryx2's
/// listener resets one counter per possible id on every read, so its default of 255 cost 256
/// atomic swaps per drain: measured at over a fifth of all CPU in a lockstep run.
pub const EVENT_ID_MAX: usize = 1;

/// What a publisher does when a subscriber's buffer is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Wait until the subscriber made room: nothing is lost (lockstep).
    Lossless,
    /// Drop the sample for that subscriber: the publisher never stalls (real time); gaps show in seq.
    NeverBlock,
}

impl Delivery {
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
type EventService = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// A publish-subscribe service with its paired event service.
pub struct Channel<T: Debug + ZeroCopySend + Copy + 'static> {
    name: String,
    pubsub: PubSub<T>,
    event: EventService,
}

/// Opens (or creates, with the fixed QoS) the service `name` carrying `T`.
pub fn open<T: Debug + ZeroCopySend + Copy + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<Channel<T>> {
    let service_name: ServiceName = name
        .try_into()
        .map_err(|e| anyhow!("invalid service name {name:?}: {e:?}"))?;
    let graph_wide = name == crate::names::STATUS || name == crate::names::SUPERVISION;
    let max_publishers = if graph_wide {
        STATUS_MAX_PUBLISHERS
    } else {
        MAX_PUBLISHERS
    };
    let (max_subscribers, buffer) = if name == crate::names::STATUS {
        (STATUS_MAX_SUBSCRIBERS, STATUS_BUFFER)
    } else {
        (MAX_SUBSCRIBERS, SUBSCRIBER_BUFFER)
    };
    let pubsub = node
        .service_builder(&service_name)
        .publish_subscribe::<T>()
        .user_header::<Stamp>()
        .max_publishers(max_publishers)
        .max_subscribers(max_subscribers)
        .max_nodes(MAX_NODES + max_publishers + max_subscribers)
        .subscriber_max_buffer_size(buffer)
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| anyhow!("cannot open service {name:?}: {e:?}"))?;
    let event = node
        .service_builder(&service_name)
        .event()
        .event_id_max_value(EVENT_ID_MAX)
        .max_notifiers(max_publishers)
        .max_listeners(max_subscribers)
        .max_nodes(MAX_NODES + max_publishers + max_subscribers)
        .open_or_create()
        .map_err(|e| anyhow!("cannot open event service {name:?}: {e:?}"))?;
    Ok(Channel {
        name: name.to_string(),
        pubsub,
        event,
    })
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Channel<T> {
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn publisher(&self, role: Role, delivery: Delivery) -> Result<Tx<T>> {
        let strategy = match delivery {
            Delivery::Lossless => BackpressureStrategy::RetryUntilDelivered,
            Delivery::NeverBlock => BackpressureStrategy::DiscardData,
        };
        let publisher = self
            .pubsub
            .publisher_builder()
            .backpressure_strategy(strategy)
            .max_loaned_samples(2)
            .create()
            .map_err(|e| anyhow!("cannot create publisher on {:?}: {e:?}", self.name))?;
        let notifier = self
            .event
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("cannot create notifier on {:?}: {e:?}", self.name))?;
        Ok(Tx {
            publisher,
            notifier,
            role,
            name: self.name.clone(),
            sent: core::cell::Cell::new(0),
        })
    }

    pub fn subscriber(&self) -> Result<Rx<T>> {
        let mut rx = self.subscriber_polled()?;
        rx.listener = Some(
            self.event
                .listener_builder()
                .create()
                .map_err(|e| anyhow!("cannot create listener on {:?}: {e:?}", self.name))?,
        );
        Ok(rx)
    }

    /// A subscriber without a listener, for a reader that polls on its own schedule: publishers
    /// then send it no wake-up at all (each wake-up is a syscall on both sides).
    pub fn subscriber_polled(&self) -> Result<Rx<T>> {
        let subscriber = self
            .pubsub
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("cannot create subscriber on {:?}: {e:?}", self.name))?;
        Ok(Rx {
            subscriber,
            listener: None,
            name: self.name.clone(),
        })
    }

    pub fn subscriber_count(&self) -> usize {
        self.pubsub.dynamic_config().number_of_subscribers()
    }
}

/// Sending end: publishes a sample with its [`Stamp`] and wakes the receivers.
pub struct Tx<T: Debug + ZeroCopySend + Copy + 'static> {
    publisher: Publisher<ipc::Service, T, Stamp>,
    notifier: Notifier<ipc::Service>,
    role: Role,
    name: String,
    sent: core::cell::Cell<u64>,
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Tx<T> {
    /// Samples sent so far.
    pub fn sent(&self) -> u64 {
        self.sent.get()
    }

    /// Publishes `payload` (copied bit for bit) stamped with graph time `sent_ns`.
    pub fn send(&self, payload: &T, sent_ns: u64) -> Result<()> {
        self.publish(payload, sent_ns)?;
        outside(|| self.notifier.notify())
            .map_err(|e| anyhow!("cannot notify on {:?}: {e:?}", self.name))?;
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
        outside(|| {
            let mut sample = self
                .publisher
                .loan_uninit()
                .map_err(|e| anyhow!("cannot loan a sample on {:?}: {e:?}", self.name))?;
            *sample.user_header_mut() = stamp;
            sample
                .write_payload(*payload)
                .send()
                .map_err(|e| anyhow!("cannot send on {:?}: {e:?}", self.name))
        })?;
        self.sent.set(self.sent.get() + 1);
        Ok(())
    }
}

/// Receiving end: a subscriber and the listener to attach to a WaitSet.
pub struct Rx<T: Debug + ZeroCopySend + Copy + 'static> {
    subscriber: Subscriber<ipc::Service, T, Stamp>,
    listener: Option<Listener<ipc::Service>>,
    name: String,
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Rx<T> {
    /// The listener to attach to a WaitSet; an error for a subscriber opened for polling.
    pub fn listener(&self) -> Result<&Listener<ipc::Service>> {
        self.listener.as_ref().ok_or_else(|| {
            anyhow!(
                "the subscriber on {:?} polls: it has no listener",
                self.name
            )
        })
    }

    /// Consumes pending wake-ups, then hands every queued sample to `f` in arrival order.
    /// Wake-ups are consumed first so a sample that arrives meanwhile still leaves one behind.
    pub fn drain(&self, mut f: impl FnMut(Stamp, T)) -> Result<usize> {
        if let Some(listener) = &self.listener {
            outside(|| listener.try_wait(|_| {}))
                .map_err(|e| anyhow!("cannot read events on {:?}: {e:?}", self.name))?;
        }
        let mut n = 0;
        while let Some((stamp, payload)) = outside(|| {
            self.subscriber
                .receive()
                .map(|s| s.map(|s| (*s.user_header(), *s.payload())))
        })
        .map_err(|e| anyhow!("cannot receive on {:?}: {e:?}", self.name))?
        {
            f(stamp, payload);
            n += 1;
        }
        Ok(n)
    }

    /// Takes the next queued sample without touching the wake-ups.
    pub fn next(&self) -> Result<Option<(Stamp, T)>> {
        Ok(self
            .subscriber
            .receive()
            .with_context(|| format!("cannot receive on {:?}", self.name))?
            .map(|s| (*s.user_header(), *s.payload())))
    }
}
