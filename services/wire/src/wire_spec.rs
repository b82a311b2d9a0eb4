//! The wire spec (`althold graph --json`): what a process in any language needs to join a graph,
//! built from the table ([`crate::graph`]) and the graph's iceoryx2 config ([`crate::iceoryx`]).

use crate::graph::{EVENT_ID, FieldType, Layout, Pattern, ROLES, SERVICES, Wire};
use crate::sample::Stamp;

fn layout_json(l: &Layout) -> serde_json::Value {
    let fields: Vec<serde_json::Value> = l
        .fields
        .iter()
        .map(|f| {
            let (ty, count) = match f.ty {
                FieldType::Prim(p) => (serde_json::json!(p), None),
                FieldType::Array(p, n) => (serde_json::json!(p), Some(n)),
                FieldType::Struct(s) => (serde_json::json!(s.type_name), None),
            };
            let mut v = serde_json::json!({
                "name": f.name,
                "offset": f.offset,
                "size": f.ty.size(),
                "type": ty,
                "unit": f.unit,
                "doc": f.doc,
            });
            if let Some(n) = count {
                v["count"] = n.into();
            }
            v
        })
        .collect();
    serde_json::json!({"size": l.size, "align": l.align, "fields": fields})
}

fn collect_types(l: &'static Layout, out: &mut serde_json::Map<String, serde_json::Value>) {
    for f in l.fields {
        if let FieldType::Struct(s) = f.ty {
            collect_types(s, out);
        }
    }
    out.insert(l.type_name.into(), layout_json(l));
}

/// What a process needs to join graph `graph` as drone `id`'s peer, in any language: the
/// iceoryx2 config, every type's layout, every service with its QoS, paired event service and
/// who publishes and subscribes, and the role and controller numbers on the wire. A configured
/// graph adds its `node_protocol` (`althold_config::GraphConfig::node_protocol`): the wire does
/// not know the config.
pub fn of(graph: &str, id: u32) -> anyhow::Result<serde_json::Value> {
    let config = crate::iceoryx::config(graph)?;
    let mut types = serde_json::Map::new();
    collect_types(&Stamp::LAYOUT, &mut types);
    let services: Vec<serde_json::Value> = SERVICES
        .iter()
        .map(|s| {
            let q = s.qos.qos();
            let mut v = serde_json::json!({
                "name": s.name(id),
                "template": s.template,
                "doc": s.doc,
                "qos_class": s.qos,
                "publishers": s.publishers,
                "subscribers": s.subscribers,
                "recorded": s.recorded,
                "event_service": {
                    "name": s.name(id),
                    "event_ids": [EVENT_ID],
                    "event_id_max_value": q.event_id_max_value,
                    "max_notifiers": q.max_notifiers,
                    "max_listeners": q.max_listeners,
                    "max_nodes": q.max_nodes,
                    "notified": "after every sample sent (heartbeats: never; they are polled)",
                },
            });
            match s.pattern {
                Pattern::PublishSubscribe { payload } => {
                    collect_types(payload, &mut types);
                    v["pattern"] = "publish_subscribe".into();
                    v["payload"] = payload.type_name.into();
                    v["payload_size"] = payload.size.into();
                    v["payload_align"] = payload.align.into();
                    v["user_header"] = Stamp::LAYOUT.type_name.into();
                    v["qos"] = serde_json::json!({
                        "max_publishers": q.max_publishers,
                        "max_subscribers": q.max_subscribers,
                        "max_nodes": q.max_nodes,
                        "subscriber_max_buffer_size": q.subscriber_max_buffer_size,
                        "subscriber_max_borrowed_samples": q.subscriber_max_borrowed_samples,
                        "history_size": q.history_size,
                        "enable_safe_overflow": q.enable_safe_overflow,
                        "publisher_max_loaned_samples": q.publisher_max_loaned_samples,
                        "backpressure": "lockstep: retry until delivered; real time: discard",
                    });
                }
                Pattern::RequestResponse { request, response } => {
                    collect_types(request, &mut types);
                    collect_types(response, &mut types);
                    v["pattern"] = "request_response".into();
                    v["request"] = request.type_name.into();
                    v["response"] = response.type_name.into();
                    v["qos"] = serde_json::json!({
                        "max_clients": q.max_publishers,
                        "max_servers": q.max_subscribers,
                        "max_nodes": q.max_nodes,
                        "max_active_requests_per_client": q.max_active_requests_per_client,
                    });
                    v["event_service"]["notified"] =
                        "by the client after every request: the server waits on it".into();
                }
            }
            v
        })
        .collect();
    let roles: Vec<serde_json::Value> = ROLES
        .iter()
        .map(|r| {
            let mut v = serde_json::to_value(r).unwrap_or_default();
            v["id"] = (r.role as u32).into();
            v
        })
        .collect();
    let controllers: serde_json::Map<String, serde_json::Value> =
        crate::sample::ControllerKind::ALL
            .iter()
            .map(|k| (k.name().to_string(), (*k as u32).into()))
            .collect();
    Ok(serde_json::json!({
        "graph": graph,
        "drone_id": id,
        "iceoryx2": {
            "version": "0.10.0",
            "service_type": "ipc",
            "prefix": crate::iceoryx::prefix(graph),
            "root_path": config.global.root_path().to_string(),
            "service_dir": config.global.service_dir().to_string(),
            "node_dir": config.global.node_dir().to_string(),
            "differs_from_defaults": {
                "global.prefix": crate::iceoryx::prefix(graph),
                "defaults.publish_subscribe.subscriber_expired_connection_buffer":
                    config.defaults.publish_subscribe.subscriber_expired_connection_buffer,
            },
            "note": "open every service with exactly these QoS values: the first process creates \
                     it, and a process asking for more is refused",
        },
        "user_header": Stamp::LAYOUT.type_name,
        "types": types,
        "services": services,
        "roles": roles,
        "controllers": controllers,
        "time": "graph time in ns: CLOCK_MONOTONIC in real time, k * Ts in lockstep",
        "type_names": "payload, user_header, request and response are iceoryx2 type names (the \
                       type_name a publisher and a subscriber must agree on); `types` has each \
                       one's repr(C) layout",
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::SUBSCRIBER_BUFFER;
    use crate::sample::Measurement;

    #[test]
    fn the_wire_spec_names_every_service_and_type() {
        let spec = of("spec-test", 3).unwrap();
        let services = spec["services"].as_array().unwrap();
        assert_eq!(services.len(), SERVICES.len());
        let meas = services
            .iter()
            .find(|s| s["name"] == "drone/3/measurement")
            .unwrap();
        assert_eq!(meas["payload"], "althold::Measurement");
        assert_eq!(meas["payload_size"], core::mem::size_of::<Measurement>());
        assert_eq!(meas["qos"]["subscriber_max_buffer_size"], SUBSCRIBER_BUFFER);
        let ty = &spec["types"]["althold::Measurement"];
        assert_eq!(ty["fields"][2]["name"], "y_m");
        assert_eq!(
            ty["fields"][2]["offset"],
            core::mem::offset_of!(Measurement, y_m)
        );
        assert_eq!(ty["fields"][2]["type"], "f64");
        assert_eq!(
            spec["types"]["althold::Stamp"]["size"],
            core::mem::size_of::<Stamp>()
        );
        assert_eq!(spec["iceoryx2"]["prefix"], "alth_spec-test_");
        // Every type a service names is described.
        for s in services {
            for key in ["payload", "request", "response"] {
                if let Some(t) = s[key].as_str() {
                    assert!(spec["types"][t].is_object(), "{t}");
                }
            }
        }
    }
}
