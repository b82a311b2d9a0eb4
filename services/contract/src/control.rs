//! The control plane: iceoryx2 request-response with answers. The controller process serves
//! `gnc/<id>/control`; `althold switch|tune|ref|status` are its clients. Each request is followed by
//! a notification on the event service of the same name, so the server wakes in its WaitSet instead
//! of polling for requests.

use anyhow::{Result, anyhow, bail};
use core::time::Duration;
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;

/// What a [`ControlRequest`] asks for.
pub mod op {
    pub const SWITCH: u32 = 1;
    pub const TUNE: u32 = 2;
    pub const REFERENCE: u32 = 3;
    pub const STATUS: u32 = 4;
}

#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("althold::ControlRequest")]
pub struct ControlRequest {
    pub op: u32,
    /// SWITCH: the controller id to activate (`sample::controller_id`).
    pub controller: u32,
    /// TUNE: Ny.
    pub ny: u64,
    /// TUNE: λ.
    pub lambda: f64,
    /// REFERENCE: y_r in metres.
    pub y_r_m: f64,
}

const MESSAGE_LEN: usize = 200;

/// The answer: ok or an error with its reason, and the controller's state after the request.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("althold::ControlResponse")]
pub struct ControlResponse {
    pub ok: u32,
    pub active: u32,
    pub switches: u64,
    pub retunes: u64,
    /// The first sample k the change applies to (a change takes effect at a sample boundary).
    pub effective_k: u64,
    pub ny: u64,
    pub lambda: f64,
    pub kp: f64,
    pub y_r_m: f64,
    pub last_seq: u64,
    pub last_y_m: f64,
    pub last_u: f64,
    pub processed: u64,
    pub rejected: u64,
    pub pid: u32,
    pub message_len: u32,
    pub message: [u8; MESSAGE_LEN],
}

impl Default for ControlResponse {
    fn default() -> Self {
        Self {
            ok: 0,
            active: 0,
            switches: 0,
            retunes: 0,
            effective_k: 0,
            ny: 0,
            lambda: 0.0,
            kp: 0.0,
            y_r_m: 0.0,
            last_seq: 0,
            last_y_m: 0.0,
            last_u: 0.0,
            processed: 0,
            rejected: 0,
            pid: 0,
            message_len: 0,
            message: [0; MESSAGE_LEN],
        }
    }
}

impl ControlResponse {
    /// Sets the human-readable answer (cut at a character boundary if too long).
    pub fn with_message(mut self, ok: bool, text: &str) -> Self {
        self.ok = u32::from(ok);
        let mut end = text.len().min(MESSAGE_LEN);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        self.message = [0; MESSAGE_LEN];
        self.message[..end].copy_from_slice(&text.as_bytes()[..end]);
        self.message_len = end as u32;
        self
    }

    pub fn message(&self) -> &str {
        let len = (self.message_len as usize).min(MESSAGE_LEN);
        core::str::from_utf8(&self.message[..len]).unwrap_or("<invalid message>")
    }

    pub fn is_ok(&self) -> bool {
        self.ok == 1
    }
}

type ControlService = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    ControlRequest,
    (),
    ControlResponse,
    (),
>;

fn open(node: &Node<ipc::Service>, name: &str) -> Result<(ControlService, EventService)> {
    let service_name: ServiceName = name
        .try_into()
        .map_err(|e| anyhow!("invalid service name {name:?}: {e:?}"))?;
    let rr = node
        .service_builder(&service_name)
        .request_response::<ControlRequest, ControlResponse>()
        .max_servers(2)
        .max_clients(16)
        .max_active_requests_per_client(4)
        .max_nodes(32)
        .open_or_create()
        .map_err(|e| anyhow!("cannot open control service {name:?}: {e:?}"))?;
    let event = node
        .service_builder(&service_name)
        .event()
        .max_notifiers(16)
        .max_listeners(2)
        .max_nodes(32)
        .open_or_create()
        .map_err(|e| anyhow!("cannot open control event service {name:?}: {e:?}"))?;
    Ok((rr, event))
}

type EventService = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// The serving end, owned by the process that carries out the requests.
pub struct ControlServer {
    server: Server<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    listener: Listener<ipc::Service>,
    _services: (ControlService, EventService),
}

/// A request being handled; answer it with [`PendingRequest::answer`], now or later.
pub type PendingRequest =
    iceoryx2::active_request::ActiveRequest<ipc::Service, ControlRequest, (), ControlResponse, ()>;

impl ControlServer {
    pub fn new(node: &Node<ipc::Service>, name: &str) -> Result<Self> {
        let (rr, event) = open(node, name)?;
        let server = rr.server_builder().create().map_err(|e| {
            anyhow!("cannot serve {name:?} (is another controller running?): {e:?}")
        })?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| anyhow!("cannot listen on {name:?}: {e:?}"))?;
        Ok(Self {
            server,
            listener,
            _services: (rr, event),
        })
    }

    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// Hands every queued request to `f`, which answers it or keeps it for later.
    pub fn drain(&self, mut f: impl FnMut(PendingRequest)) -> Result<()> {
        self.listener
            .try_wait(|_| {})
            .map_err(|e| anyhow!("control events: {e:?}"))?;
        while let Some(request) = self
            .server
            .receive()
            .map_err(|e| anyhow!("cannot receive a control request: {e:?}"))?
        {
            f(request);
        }
        Ok(())
    }
}

/// Answers a request; a client that went away is not an error of the server.
pub fn answer(request: PendingRequest, response: ControlResponse) {
    let _ = request.send_copy(response);
}

/// The calling end, used by the CLI.
pub struct ControlClient {
    client: Client<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    notifier: Notifier<ipc::Service>,
    name: String,
    _services: (ControlService, EventService),
}

impl ControlClient {
    pub fn new(node: &Node<ipc::Service>, name: &str) -> Result<Self> {
        let (rr, event) = open(node, name)?;
        let client = rr
            .client_builder()
            .create()
            .map_err(|e| anyhow!("cannot create a client of {name:?}: {e:?}"))?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("cannot notify {name:?}: {e:?}"))?;
        Ok(Self {
            client,
            notifier,
            name: name.to_string(),
            _services: (rr, event),
        })
    }

    /// Sends `request` and waits up to `timeout` for the answer.
    pub fn call(&self, request: ControlRequest, timeout: Duration) -> Result<ControlResponse> {
        let start = std::time::Instant::now();
        // The server may not be connected yet right after this client was created.
        let pending = loop {
            let pending = self
                .client
                .send_copy(request)
                .map_err(|e| anyhow!("cannot send to {:?}: {e:?}", self.name))?;
            if pending.is_connected() || start.elapsed() > timeout {
                break pending;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        let _ = self.notifier.notify();
        loop {
            if let Some(response) = pending
                .receive()
                .map_err(|e| anyhow!("cannot receive from {:?}: {e:?}", self.name))?
            {
                return Ok(*response.payload());
            }
            if start.elapsed() > timeout {
                bail!(
                    "no answer from {:?} within {:.1} s (is the graph running?)",
                    self.name,
                    timeout.as_secs_f64()
                );
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_are_cut_at_character_boundaries() {
        let r = ControlResponse::default().with_message(false, &"é".repeat(150));
        assert!(r.message().chars().all(|c| c == 'é'));
        assert_eq!(r.message().len(), 200);
        assert!(!r.is_ok());
        assert_eq!(
            ControlResponse::default()
                .with_message(true, "ok")
                .message(),
            "ok"
        );
    }
}
