//! The controller process: receives y(k) on `gnc/<id>/measurement`, answers each one with u(k) on
//! `gnc/<id>/command`, and applies reference updates from `gnc/<id>/reference`.
//! The control math lives in the pure `althold-controller` crate; this is the thin shell around it.

use althold_controller::gmvss::{self, Tuning};
use althold_controller::{ControlOutput, Controller, Kind, Model};
use althold_services::clock::monotonic_ns;
use althold_services::config::GraphConfig;
use althold_services::names;
use althold_services::ports::{self, Delivery};
use althold_services::runtime::{HEARTBEAT_PERIOD, Heartbeat, NodeArgs, WaitSetRunResult, ws_err};
use althold_services::sample::{Command, Measurement, Reference, Role, controller_id, state};
use anyhow::{Context, Result, anyhow, bail};
use iceoryx2::prelude::*;

/// The model of the config as the controller library sees it.
pub fn model(cfg: &GraphConfig) -> Result<Model> {
    let m = &cfg.model;
    Model::from_rows(&m.a, &m.b, &m.c, &m.gamma, &m.sigma2_w, m.sigma2_v)
        .map_err(|e| anyhow!("model: {e}"))
}

pub fn tuning(cfg: &GraphConfig) -> Tuning {
    let g = &cfg.controller.gmvss;
    Tuning {
        ny: g.ny,
        lambda: g.lambda,
        riccati_tol: g.riccati_tol,
        riccati_max_iter: g.riccati_max_iter,
    }
}

/// The GMVSS design of the config.
pub fn gmvss_design(cfg: &GraphConfig) -> Result<gmvss::Design> {
    gmvss::design(&model(cfg)?, tuning(cfg)).map_err(|e| anyhow!("GMVSS design failed: {e}"))
}

/// Builds the controller selected by `controller.kind`, starting from rest at `y0`.
pub fn build(cfg: &GraphConfig, y0: f64) -> Result<Box<dyn Controller>> {
    let c = &cfg.controller;
    let kind = Kind::parse(&c.kind).ok_or_else(|| {
        anyhow!(
            "unknown controller {:?}: expected gmvss, p or openloop",
            c.kind
        )
    })?;
    Ok(match kind {
        Kind::Gmvss => Box::new(gmvss::Gmvss::new(gmvss_design(cfg)?, y0, 0.0)),
        Kind::P => Box::new(althold_controller::p::P::new(c.p.kp, 0.0)),
        Kind::OpenLoop => Box::new(althold_controller::openloop::OpenLoop::new(
            c.openloop.u0,
            c.openloop.u1,
            c.openloop.step_at,
        )),
    })
}

pub fn wire_id(kind: Kind) -> u32 {
    match kind {
        Kind::P => controller_id::P,
        Kind::Gmvss => controller_id::GMVSS,
        Kind::OpenLoop => controller_id::OPEN_LOOP,
    }
}

/// Hosts one controller and answers every measurement with exactly one command.
pub struct Host {
    controller: Box<dyn Controller>,
    y_r: f64,
    last: ControlOutput,
    drone_id: u32,
    pub processed: u64,
    pub rejected: u64,
}

impl Host {
    pub fn new(cfg: &GraphConfig) -> Result<Host> {
        Ok(Host {
            controller: build(cfg, cfg.plant.y0_m)?,
            y_r: cfg.controller.reference_m,
            last: ControlOutput { u: 0.0, du: 0.0 },
            drone_id: cfg.graph.drone_id,
            processed: 0,
            rejected: 0,
        })
    }

    pub fn set_reference(&mut self, y_r: f64) {
        self.y_r = y_r;
    }

    /// The command for measurement `m`. A non-finite altitude is not fed to the controller: the
    /// answer holds the last thrust (Δu = 0), so the loop keeps its one-command-per-sample rhythm.
    pub fn answer(&mut self, m: &Measurement) -> Command {
        let out = if m.y_m.is_finite() {
            self.processed += 1;
            self.controller.step(m.seq, m.y_m, self.y_r)
        } else {
            self.rejected += 1;
            ControlOutput {
                u: self.last.u,
                du: 0.0,
            }
        };
        self.last = out;
        Command {
            seq: m.seq,
            meas_time_ns: m.time_ns,
            u: out.u,
            du: out.du,
            y_r_m: self.y_r,
            controller: wire_id(self.controller.kind()),
            drone_id: self.drone_id,
        }
    }
}

pub fn run(args: &NodeArgs) -> Result<()> {
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
    let mut host = Host::new(cfg)?;
    let (min, max) = (
        cfg.controller.reference_min_m,
        cfg.controller.reference_max_m,
    );
    let node = althold_services::node::create(&cfg.graph.name, Role::Controller, id)?;
    let delivery = Delivery::for_mode(args.lockstep);
    let meas_rx = ports::open::<Measurement>(&node, &names::gnc_measurement(id))?.subscriber()?;
    let ref_rx = ports::open::<Reference>(&node, &names::gnc_reference(id))?.subscriber()?;
    let cmd_tx = ports::open::<Command>(&node, &names::gnc_command(id))?
        .publisher(Role::Controller, delivery)?;
    let heartbeat = Heartbeat::new(&node, Role::Controller, id)?;

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ws_err)?;
    let g_meas = waitset
        .attach_notification(meas_rx.listener())
        .map_err(ws_err)?;
    let g_ref = waitset
        .attach_notification(ref_rx.listener())
        .map_err(ws_err)?;
    let g_beat = waitset.attach_interval(HEARTBEAT_PERIOD).map_err(ws_err)?;
    heartbeat.publish(state::READY, 0, 0)?;
    tracing::info!(controller = %cfg.controller.kind, "controller ready");

    let mut failure: Option<anyhow::Error> = None;
    loop {
        let result = waitset.wait_and_process_once(|attachment| {
            let mut step = || -> Result<()> {
                if attachment.has_event_from(&g_ref) || attachment.has_event_from(&g_meas) {
                    // References first, so a reference sent before a measurement applies to it.
                    ref_rx.drain(|_, r| {
                        if r.y_r_m.is_finite() && (min..=max).contains(&r.y_r_m) {
                            host.set_reference(r.y_r_m);
                        } else {
                            host.rejected += 1;
                            tracing::warn!(
                                y_r = r.y_r_m,
                                "reference outside [{min}, {max}] m refused"
                            );
                        }
                    })?;
                    let mut send_err = None;
                    meas_rx.drain(|stamp, m| {
                        let cmd = host.answer(&m);
                        // Lockstep: the command leaves at the graph time the measurement arrived.
                        let now = if args.lockstep {
                            stamp.sent_ns
                        } else {
                            monotonic_ns()
                        };
                        if let Err(e) = cmd_tx.send(&cmd, now) {
                            send_err = Some(e);
                        }
                    })?;
                    if let Some(e) = send_err {
                        return Err(e);
                    }
                }
                if attachment.has_event_from(&g_beat) {
                    heartbeat.publish(state::RUNNING, host.processed, host.rejected)?;
                }
                Ok(())
            };
            match step() {
                Ok(()) => CallbackProgression::Continue,
                Err(e) => {
                    failure = Some(e);
                    CallbackProgression::Stop
                }
            }
        });
        if let Some(e) = failure.take() {
            return Err(e).context("controller");
        }
        match result {
            Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => break,
            Ok(_) => {}
            Err(e) => bail!("controller waitset failed: {e:?}"),
        }
    }
    let _ = heartbeat.publish(state::STOPPING, host.processed, host.rejected);
    tracing::info!(
        processed = host.processed,
        rejected = host.rejected,
        "controller stopped"
    );
    Ok(())
}
