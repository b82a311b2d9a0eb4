//! The control plane's ports: request-response with answers. A server wakes in its WaitSet on
//! the notification that follows each request instead of polling; a client waits for its answer
//! with a deadline. The request and response types are the wire's ([`althold_wire::control`]).

use crate::error::{Error, Result};
pub use althold_wire::control::*;
use core::time::Duration;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;

/// The gateway's end of `drone/<id>/control`.
pub type DroneServer = Server<DroneRequest, DroneResponse>;
/// A client of `drone/<id>/control`.
pub type DroneClient = Client<DroneRequest, DroneResponse>;
/// The simulated plant's end of `drone/<id>/plant/control`.
pub type PlantServer = Server<PlantRequest, PlantResponse>;
/// A client of `drone/<id>/plant/control`.
pub type PlantClient = Client<PlantRequest, PlantResponse>;
/// The launcher's end of `graph/supervisor`.
pub type SupervisorServer = Server<SupervisorRequest, SupervisorResponse>;
/// A client of `graph/supervisor`.
pub type SupervisorClient = Client<SupervisorRequest, SupervisorResponse>;

type RrService<Req, Resp> =
    iceoryx2::service::port_factory::request_response::PortFactory<ipc::Service, Req, (), Resp, ()>;
use crate::ports::EventService;

/// Payloads of the control plane.
pub use althold_wire::graph::Wire as Payload;

fn open<Req: Payload, Resp: Payload>(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<(RrService<Req, Resp>, EventService)> {
    let service_name: ServiceName = name
        .try_into()
        .map_err(|e| Error::service(name, format!("invalid service name {name:?}"), e))?;
    let q = althold_wire::graph::QosClass::Control.qos();
    let rr = node
        .service_builder(&service_name)
        .request_response::<Req, Resp>()
        .max_servers(q.max_subscribers)
        .max_clients(q.max_publishers)
        .max_active_requests_per_client(q.max_active_requests_per_client)
        .max_nodes(q.max_nodes)
        .open_or_create()
        .map_err(|e| Error::service(name, format!("cannot open control service {name:?}"), e))?;
    let event = crate::ports::open_event(node, &service_name, &q)?;
    Ok((rr, event))
}

/// A request being handled; answer it with [`answer`], now or later.
pub type Pending<Req, Resp> =
    iceoryx2::active_request::ActiveRequest<ipc::Service, Req, (), Resp, ()>;
/// A controller request being handled.
pub type PendingRequest = Pending<ControlRequest, ControlResponse>;

/// The serving end, owned by the process that carries out the requests.
pub struct Server<Req: Payload, Resp: Payload> {
    server: iceoryx2::port::server::Server<ipc::Service, Req, (), Resp, ()>,
    listener: Listener<ipc::Service>,
    name: String,
    _services: (RrService<Req, Resp>, EventService),
}

/// The controller's end of `gnc/<id>/control`.
pub type ControlServer = Server<ControlRequest, ControlResponse>;
/// The link's end of `link/<id>/control`.
pub type LinkServer = Server<LinkRequest, LinkResponse>;

impl<Req: Payload, Resp: Payload> Server<Req, Resp> {
    /// Serves control plane `plane` of drone `id`.
    pub fn new(
        node: &Node<ipc::Service>,
        plane: althold_wire::graph::ControlPlane<Req, Resp>,
        id: u32,
    ) -> Result<Self> {
        let name = &plane.name(id);
        let (rr, event) = open::<Req, Resp>(node, name)?;
        let server = rr.server_builder().create().map_err(|e| {
            Error::service(
                name,
                format!("cannot serve {name:?} (is another one serving it?)"),
                e,
            )
        })?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| Error::service(name, format!("cannot listen on {name:?}"), e))?;
        Ok(Self {
            server,
            listener,
            name: name.to_string(),
            _services: (rr, event),
        })
    }

    /// The listener to attach to a WaitSet: a request arrived.
    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// Hands every queued request to `f`, which answers it or keeps it for later.
    pub fn drain(&self, mut f: impl FnMut(Pending<Req, Resp>)) -> Result<()> {
        self.try_drain(|request| {
            f(request);
            Ok::<(), Error>(())
        })
    }

    /// [`Self::drain`] with a handler that may fail: the first error stops the drain and is
    /// returned (later requests stay queued).
    pub fn try_drain<E: From<Error>>(
        &self,
        mut f: impl FnMut(Pending<Req, Resp>) -> core::result::Result<(), E>,
    ) -> core::result::Result<(), E> {
        self.listener.try_wait(|_| {}).map_err(|e| {
            Error::service(&self.name, format!("control events of {:?}", self.name), e)
        })?;
        while let Some(request) = self.server.receive().map_err(|e| {
            Error::service(
                &self.name,
                format!("cannot receive a request on {:?}", self.name),
                e,
            )
        })? {
            f(request)?;
        }
        Ok(())
    }
}

/// Answers a request; a client that went away is not an error of the server.
pub fn answer<Req: Payload, Resp: Payload>(request: Pending<Req, Resp>, response: Resp) {
    let _ = request.send_copy(response);
}

/// The calling end, used by the CLI.
pub struct Client<Req: Payload, Resp: Payload> {
    client: iceoryx2::port::client::Client<ipc::Service, Req, (), Resp, ()>,
    notifier: Notifier<ipc::Service>,
    name: String,
    _services: (RrService<Req, Resp>, EventService),
}

/// A client of `gnc/<id>/control`.
pub type ControlClient = Client<ControlRequest, ControlResponse>;
/// A client of `link/<id>/control`.
pub type LinkClient = Client<LinkRequest, LinkResponse>;

impl<Req: Payload, Resp: Payload> Client<Req, Resp> {
    /// A client of control plane `plane` of drone `id`.
    pub fn new(
        node: &Node<ipc::Service>,
        plane: althold_wire::graph::ControlPlane<Req, Resp>,
        id: u32,
    ) -> Result<Self> {
        let name = &plane.name(id);
        let (rr, event) = open::<Req, Resp>(node, name)?;
        let client = rr
            .client_builder()
            .create()
            .map_err(|e| Error::service(name, format!("cannot create a client of {name:?}"), e))?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| Error::service(name, format!("cannot notify {name:?}"), e))?;
        Ok(Self {
            client,
            notifier,
            name: name.to_string(),
            _services: (rr, event),
        })
    }

    /// Sends `request` without waiting: poll the answer with [`Asked::answer`]. For a caller
    /// that must not block (the launcher's live status line).
    pub fn ask(&self, request: Req) -> Result<Asked<Req, Resp>> {
        let pending = self.client.send_copy(request).map_err(|e| {
            Error::service(&self.name, format!("cannot send to {:?}", self.name), e)
        })?;
        let _ = self.notifier.notify();
        Ok(Asked {
            pending,
            since: std::time::Instant::now(),
        })
    }

    /// Sends `request` and waits up to `timeout` for the answer.
    pub fn call(&self, request: Req, timeout: Duration) -> Result<Resp> {
        let start = std::time::Instant::now();
        // The server may not be connected yet right after this client was created.
        let pending = loop {
            let pending = self.client.send_copy(request).map_err(|e| {
                Error::service(&self.name, format!("cannot send to {:?}", self.name), e)
            })?;
            if pending.is_connected() || start.elapsed() > timeout {
                break pending;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        let _ = self.notifier.notify();
        loop {
            if let Some(response) = pending.receive().map_err(|e| {
                Error::service(
                    &self.name,
                    format!("cannot receive from {:?}", self.name),
                    e,
                )
            })? {
                return Ok(*response.payload());
            }
            if start.elapsed() > timeout {
                return Err(Error::NoAnswer {
                    service: self.name.clone(),
                    waited: timeout,
                });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

/// A request sent with [`Client::ask`], its answer still to come.
pub struct Asked<Req: Payload, Resp: Payload> {
    pending: iceoryx2::pending_response::PendingResponse<ipc::Service, Req, (), Resp, ()>,
    /// When it was sent.
    pub since: std::time::Instant,
}

impl<Req: Payload, Resp: Payload> Asked<Req, Resp> {
    /// The answer, if it has come.
    pub fn answer(&self) -> Option<Resp> {
        match self.pending.receive() {
            Ok(Some(r)) => Some(*r.payload()),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Errors say what failed on which service and keep iceoryx2's error as the source; a
    /// request nobody serves is a `NoAnswer`, not a string.
    #[test]
    fn errors_are_typed_and_keep_iceoryx2_as_the_source() {
        use althold_wire::graph::Role;
        use althold_wire::graph::{self, QosClass};
        use althold_wire::sample::Measurement;
        let name = format!("errtest-{}", std::process::id());
        let node = crate::node::create(&name, Role::Tool, 0).unwrap();
        let client = ControlClient::new(&node, graph::GNC_CONTROL, 0).unwrap();
        match client.call(ControlRequest::default(), Duration::from_millis(30)) {
            Err(Error::NoAnswer { service, waited }) => {
                assert_eq!(service, "gnc/0/control");
                assert_eq!(waited, Duration::from_millis(30));
            }
            other => panic!("expected NoAnswer, got {other:?}"),
        }
        // A service created with few publishers cannot be opened asking for many.
        let _small = crate::ports::open_named::<Measurement>(&node, "t/x", QosClass::Data).unwrap();
        let Err(e) = crate::ports::open_named::<Measurement>(&node, "t/x", QosClass::Status) else {
            panic!("opened with incompatible QoS");
        };
        assert!(e.to_string().contains("cannot open service \"t/x\""), "{e}");
        let source = std::error::Error::source(&e).expect("iceoryx2's error as the source");
        assert!(
            source
                .downcast_ref::<iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError>()
                .is_some(),
            "{source:?}"
        );
        drop((client, _small, node));
        crate::node::remove_graph_resources(&name).unwrap();
    }
}
