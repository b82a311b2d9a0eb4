//! `althold up`: check the config, then launch and supervise the graph ([`althold::launcher`]).

use super::*;
use crate::cli::*;
use althold::launcher::{self, UpOptions};
use althold_studies::sim;
use althold_wire::graph::Role;
use anyhow::{Context, Result, bail};

pub fn run(a: UpArgs) -> Result<i32> {
    let mut config = load_config(a.config.as_ref())?;
    apply_flags(&mut config, &a)?;
    apply_views(&mut config, &a)?;
    apply_realtime(&mut config, &a)?;
    apply_part(&mut config, &a)?;
    config.expand_profile()?;
    check(&config, &a)?;
    let duration = a
        .duration
        .as_deref()
        .map(althold_config::duration::parse_duration)
        .transpose()
        .context("--duration")?;
    if duration.is_some_and(|d| d.is_zero()) {
        bail!("--duration must be longer than 0 s (e.g. 30s)");
    }
    if a.lockstep && duration.is_some() {
        bail!("--duration is real time; in lockstep use --steps N");
    }
    let with = optional_roles(&a)?;
    let opts = UpOptions {
        config,
        lockstep: a.lockstep,
        steps: a.steps,
        duration,
        record_dir: a.record.unwrap_or_else(launcher::default_record_dir),
        drones: a.drones,
        scratch: false,
        with,
    };
    launcher::up(&opts)
}

/// The flags that set a config key as they are.
fn apply_flags(config: &mut GraphConfig, a: &UpArgs) -> Result<()> {
    if let Some(host) = a.drone.clone() {
        if host.trim().is_empty() {
            bail!(
                "--drone needs the drone's address (e.g. 192.168.1.1, or 127.0.0.1 for `althold emulate-drone`)"
            );
        }
        if a.lockstep || a.steps.is_some() {
            bail!("--drone flies in real time: --lockstep and --steps are for the simulated plant");
        }
        config.drone.host = host;
    }
    if let Some(p) = a.at_port {
        config.drone.at_port = p;
    }
    if let Some(p) = a.navdata_port {
        config.drone.navdata_port = p;
    }
    if let Some(k) = a.controller.clone() {
        config.controller.kind = k;
    }
    if let Some(s) = a.seed {
        config.graph.seed = s;
    }
    if let Some(n) = a.name.clone() {
        config.graph.name = n;
    }
    if let Some(s) = a.uplink.clone() {
        config.link.uplink = s;
    }
    if let Some(s) = a.downlink.clone() {
        config.link.downlink = s;
    }
    if a.naive_loss {
        config.controller.loss_aware = false;
    }
    for n in &a.node {
        config
            .node
            .push(althold_config::config::NodeConfig::parse_cli(n)?);
    }
    for at in &a.at {
        config
            .schedule
            .push(althold_config::config::ScheduledAction::parse_at(at)?);
    }
    if let Some(p) = a.profile.clone() {
        config.controller.profile = p;
    }
    if let Some(x) = a.excite.clone() {
        config.excite.signal = if x.trim() == "off" { String::new() } else { x };
    }
    Ok(())
}

/// `--live` and `--web`: real time only, and said when they listen beyond loopback.
fn apply_views(config: &mut GraphConfig, a: &UpArgs) -> Result<()> {
    if let Some(addr) = &a.live {
        if a.lockstep {
            bail!(
                "--live runs in real time: in lockstep a viewer that falls behind would pace the loop \
                 (open the recording in Foxglove instead)"
            );
        }
        if !addr.is_empty() {
            config.live.addr = addr.clone();
        }
        let (host, _) = config.live.host_port().context("--live")?;
        if !host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
        {
            tracing::warn!(
                "--live {}: listening beyond loopback; the server only sends, but anyone who \
                 reaches it sees the flight",
                config.live.addr
            );
        }
    }
    if let Some(addr) = &a.web {
        if a.lockstep {
            bail!(
                "--web runs in real time: in lockstep a reader that falls behind would pace the \
                 loop (open the recording instead)"
            );
        }
        if !addr.is_empty() {
            config.web.addr = addr.clone();
        }
        if a.web_control {
            config.web.control = true;
        }
        let at = config.web.socket_addr().context("--web")?;
        if !at.ip().is_loopback() {
            tracing::warn!(
                "--web {at}: listening beyond loopback; anyone who reaches it sees the flight{}",
                if config.web.control {
                    " (commands still need the token printed at start)"
                } else {
                    ""
                }
            );
        }
    }
    Ok(())
}

/// `--realtime[=PRIO]`.
fn apply_realtime(config: &mut GraphConfig, a: &UpArgs) -> Result<()> {
    if let Some(priority) = &a.realtime {
        if a.lockstep {
            bail!(
                "--realtime is for real time: lockstep's processes poll, and polling at a \
                 real-time priority would starve the machine"
            );
        }
        let rt = &mut config.realtime;
        rt.priority = match (priority.as_str(), rt.priority) {
            ("", 0) => 50,
            ("", configured) => configured,
            (p, _) => match p.parse::<u32>() {
                Ok(p @ 1..=99) => p,
                _ => bail!(
                    "--realtime={p}: a SCHED_FIFO priority is 1 to 99 (--realtime alone: \
                     realtime.priority of the config, else 50; without it, normal scheduling)"
                ),
            },
        };
        rt.lock_memory = true;
    }
    Ok(())
}

/// `--part drone|ground` and the tunnel's flags.
fn apply_part(config: &mut GraphConfig, a: &UpArgs) -> Result<()> {
    if let Some(part) = &a.part {
        let t = &mut config.tunnel;
        t.part = match part.as_str() {
            "drone" => althold_wire::graph::Part::Drone,
            _ => althold_wire::graph::Part::Ground,
        };
        if !a.listen.is_empty() {
            t.listen = a.listen.clone();
        }
        if !a.connect.is_empty() {
            t.connect = a.connect.clone();
        }
        if let Some(f) = &a.secret {
            let f = std::path::absolute(f).with_context(|| format!("--secret {}", f.display()))?;
            t.secret_file = f.display().to_string();
        }
        t.insecure |= a.insecure;
        if let Some(n) = &a.namespace {
            t.namespace = n.clone();
        }
    }
    Ok(())
}

/// Everything that can be refused before anything starts.
fn check(config: &GraphConfig, a: &UpArgs) -> Result<()> {
    config.validate()?;
    if !a.lockstep && config.realtime.enabled() {
        althold_runtime::rt::check(&config.realtime).context(
            "real-time scheduling was asked for (--realtime or [realtime]) and is not permitted here",
        )?;
    }
    if a.lockstep {
        althold_runtime::rt::check_lockstep(&config.graph.lockstep_cpus)?;
    }
    if a.steps == Some(0) {
        bail!("--steps must be at least 1");
    }
    // An action the run never reaches is a mistake, not a plan.
    if let Some(steps) = a.steps
        && let Some(late) = config.schedule.iter().find(|s| s.at >= steps)
    {
        bail!(
            "the action {:?} is scheduled for k = {}, but the run has only {steps} samples \
             (k = 0 .. {})",
            late.action,
            late.at,
            steps - 1
        );
    }
    // Fail before starting anything if the controller cannot be designed, or if a tuning it
    // would fly does not hold the loop.
    althold_controller_node::build(config, config.plant.y0_m)?;
    if !a.force {
        sim::check_tunings(config).context(
            "a tuning this run would fly is refused (--force flies it anyway; `althold design` \
             shows the check)",
        )?;
    }
    Ok(())
}

/// `--with` names to roles (whether each may be asked for is the launcher's check), and the
/// views `--live` and `--web` start.
fn optional_roles(a: &UpArgs) -> Result<Vec<Role>> {
    // Names to roles here; whether each may be asked for is the launcher's check.
    let with = a
        .with
        .iter()
        .map(|name| {
            Role::parse(name).with_context(|| {
                format!(
                    "--with {name:?}: not an optional node ({})",
                    optional_names()
                )
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let mut with = with;
    if a.live.is_some() && !with.contains(&Role::Viewer) {
        with.push(Role::Viewer);
    }
    if a.web.is_some() && !with.contains(&Role::Web) {
        with.push(Role::Web);
    }
    Ok(with)
}

/// The optional nodes of the graph table, for messages.
fn optional_names() -> String {
    let names: Vec<&str> = althold_wire::graph::ROLES
        .iter()
        .filter(|r| r.optional)
        .map(|r| r.name)
        .collect();
    if names.is_empty() {
        "the graph table has none".into()
    } else {
        names.join(", ")
    }
}
