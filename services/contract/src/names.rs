//! Service names. The drone side and the ground side of drone `<id>` are namespaced by the id, so one
//! graph can carry many drones; separate graphs are kept apart by the iceoryx2 prefix ([`crate::node`]).

/// Measurements as sampled on the drone: plant/gateway → link.
pub fn drone_measurement(id: u32) -> String {
    format!("drone/{id}/measurement")
}
/// Commands as delivered to the drone: link → plant/gateway.
pub fn drone_command(id: u32) -> String {
    format!("drone/{id}/command")
}
/// Measurements as delivered to the ground: link → controller.
pub fn gnc_measurement(id: u32) -> String {
    format!("gnc/{id}/measurement")
}
/// Commands as sent by the ground: controller → link.
pub fn gnc_command(id: u32) -> String {
    format!("gnc/{id}/command")
}
/// The reference in force, announced by the controller at start and on every change.
pub fn gnc_reference(id: u32) -> String {
    format!("gnc/{id}/reference")
}
/// Control plane (request-response): CLI → controller.
pub fn gnc_control(id: u32) -> String {
    format!("gnc/{id}/control")
}
/// Changes as they took effect (switch, retune, reference): controller → recorder.
pub fn gnc_event(id: u32) -> String {
    format!("gnc/{id}/event")
}
/// Lockstep barrier: link → plant.
pub fn sim_step(id: u32) -> String {
    format!("sim/{id}/step")
}
/// Heartbeats and lifecycle of every process of the graph.
pub const STATUS: &str = "graph/status";

/// Control plane of drone `<id>`'s link (request-response): CLI → link.
pub fn link_control(id: u32) -> String {
    format!("link/{id}/control")
}
/// Impairment changes as they took effect: link → recorder.
pub fn link_event(id: u32) -> String {
    format!("link/{id}/event")
}

/// Control plane of drone `<id>`'s gateway (request-response): CLI → gateway.
pub fn drone_control(id: u32) -> String {
    format!("drone/{id}/control")
}

/// Faults and recoveries (failsafe transitions, restarts): plant/gateway and launcher → recorder.
pub const SUPERVISION: &str = "graph/supervision";

/// The launcher's supervisor (request-response): restarts per process, for `althold status`.
pub const SUPERVISOR: &str = "graph/supervisor";
