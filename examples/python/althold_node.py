"""A small althold node SDK for Python: join a graph and put your own controller in the loop.

Everything about the wire comes from `althold graph --json` (the graph table): the ctypes
structs (checked field by field against the Rust layouts), the iceoryx2 prefix, every service's
name and QoS. Nothing here is a hand-copied size, offset or name. Needs PyPI `iceoryx2==0.10.0`.

    import althold_node

    class Hover:
        def step(self, y, y_r):           # y: the measurement (y.y_m, y.seq, y.time_ns, ...)
            return 0.8 * (y_r - y.y_m)    # u(k); clamped to [-1, 1], NaN refused

    althold_node.run_controller("hover", Hover())

Started by `althold up` (a [[node]] entry, or `--node NAME=COMMAND`) it needs no arguments:
the launcher passes ALTHOLD_GRAPH, ALTHOLD_NODE, ALTHOLD_DRONE_ID, ALTHOLD_LOCKSTEP and
ALTHOLD_BIN. By hand: `python3 pd_controller.py --name GRAPH [--node NAME] [--drone-id ID]
[--lockstep] [--althold PATH]`.

Like the Rust SDK (`althold-node`): every request of `gnc/<id>/ext/request` is answered with a
proposal on `gnc/<id>/ext/proposal`; in lockstep in order, stamped with graph time; in real time
only the newest (an answer to an older one would come too late). A heartbeat on `graph/status`
lets the launcher supervise the node. The rules it follows are the node protocol,
docs/node-protocol.md (`althold node check -- python3 your_node.py` checks a node against it).
"""

import argparse
import ctypes
import json
import os
import signal
import subprocess
import sys
import time

import iceoryx2 as iox2

PRIMS = {
    "u8": ctypes.c_uint8,
    "u32": ctypes.c_uint32,
    "i32": ctypes.c_int32,
    "u64": ctypes.c_uint64,
    "f64": ctypes.c_double,
}

HEARTBEAT_PERIOD_S = 0.2


def wire_spec(althold, graph, drone_id):
    """`althold graph --json` for this graph and drone."""
    out = subprocess.run(
        [althold, "graph", "--json", "--name", graph, "--drone-id", str(drone_id)],
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout)


def build_types(spec):
    """ctypes.Structure classes for every type of the spec, checked against its layout."""
    built = {}

    def build(name):
        if name in built:
            return built[name]
        desc = spec["types"][name]
        fields = []
        for f in desc["fields"]:
            if f["type"] in PRIMS:
                t = PRIMS[f["type"]]
                if "count" in f:
                    t = t * f["count"]
            else:
                t = build(f["type"])
            fields.append((f["name"], t))
        cls = type(
            name.replace("::", "_"),
            (ctypes.Structure,),
            {"_fields_": fields, "type_name": staticmethod(lambda n=name: n)},
        )
        if ctypes.sizeof(cls) != desc["size"] or ctypes.alignment(cls) != desc["align"]:
            raise RuntimeError(f"{name}: ctypes layout differs from the Rust one")
        for f in desc["fields"]:
            if getattr(cls, f["name"]).offset != f["offset"]:
                raise RuntimeError(f"{name}.{f['name']}: offset differs from the Rust one")
        built[name] = cls
        return cls

    for name in spec["types"]:
        build(name)
    return built


class Port:
    """One publish-subscribe service of the graph and its paired event service."""

    def __init__(self, node, spec, types, template):
        self.desc = next(s for s in spec["services"] if s["template"] == template)
        self.payload = types[self.desc["payload"]]
        self.header = types[spec["user_header"]]
        q = self.desc["qos"]
        name = iox2.ServiceName.new(self.desc["name"])
        # open_or_create with every QoS value of the table: whoever comes first creates the
        # service exactly as the Rust processes would.
        self.service = (
            node.service_builder(name)
            .publish_subscribe(self.payload)
            .user_header(self.header)
            .max_publishers(q["max_publishers"])
            .max_subscribers(q["max_subscribers"])
            .max_nodes(q["max_nodes"])
            .subscriber_max_buffer_size(q["subscriber_max_buffer_size"])
            .subscriber_max_borrowed_samples(q["subscriber_max_borrowed_samples"])
            .history_size(q["history_size"])
            .enable_safe_overflow(q["enable_safe_overflow"])
            .open_or_create()
        )
        e = self.desc["event_service"]
        self.event = (
            node.service_builder(name)
            .event()
            .event_id_max_value(e["event_id_max_value"])
            .max_notifiers(e["max_notifiers"])
            .max_listeners(e["max_listeners"])
            .max_nodes(e["max_nodes"])
            .open_or_create()
        )


class Publisher:
    """Sends samples stamped with the per-hop header, and wakes the subscribers."""

    def __init__(self, port, role, lockstep):
        self.port = port
        strategy = (
            iox2.BackpressureStrategy.RetryUntilDelivered
            if lockstep
            else iox2.BackpressureStrategy.DiscardData
        )
        self.publisher = (
            port.service.publisher_builder()
            .backpressure_strategy(strategy)
            .max_loaned_samples(port.desc["qos"]["publisher_max_loaned_samples"])
            .create()
        )
        self.notifier = port.event.notifier_builder().create()
        self.role = role
        self.sent = 0

    def send(self, payload, sent_ns, notify=True):
        stamp = self.port.header(sent_ns=sent_ns, pub_seq=self.sent, role=self.role)
        sample = self.publisher.loan_uninit()
        ctypes.memmove(sample.user_header_ptr, ctypes.byref(stamp), ctypes.sizeof(stamp))
        sample = sample.write_payload(payload)
        sample.send()
        self.sent += 1
        if notify:
            self.notifier.notify()


class Subscriber:
    """Receives samples; `wait` blocks until one is announced or `timeout_s` passed."""

    def __init__(self, port):
        # No history: a node that starts (or restarts) late acts only on what comes from now
        # on; the publishers keep their last samples for a restarted recorder.
        self.subscriber = port.service.subscriber_builder().history_request(0).create()
        self.listener = port.event.listener_builder().create()

    def wait(self, timeout_s):
        """Waits until a sample is announced, `timeout_s` passed or a signal came.

        A signal interrupts the wait (EINTR): SIGTERM and SIGINT, whose handlers ask the loop to
        stop, but also SIGSTOP/SIGCONT (a debugger, a suspended terminal), which is not a stop
        (node protocol X2). The caller decides by its own stop flag."""
        try:
            self.listener.timed_wait(iox2.Duration.from_secs_f64(timeout_s))
        except iox2.ListenerWaitError:
            pass

    def receive_all(self):
        """(stamp, payload) copies of every sample queued now."""
        out = []
        while True:
            sample = self.subscriber.receive()
            if sample is None:
                return out
            stamp = type(sample.user_header().contents).from_buffer_copy(
                sample.user_header().contents
            )
            payload = type(sample.payload().contents).from_buffer_copy(
                sample.payload().contents
            )
            sample.delete()
            out.append((stamp, payload))


class Graph:
    """A node of graph `graph` (its iceoryx2 prefix), with the spec's types and roles."""

    def __init__(self, graph, drone_id, althold):
        self.spec = wire_spec(althold, graph, drone_id)
        self.types = build_types(self.spec)
        self.roles = {r["name"]: r["id"] for r in self.spec["roles"]}
        iox2.set_log_level_from_env_or(iox2.LogLevel.Warn)
        cfg = iox2.config.default()
        cfg.global_cfg.prefix = iox2.FileName.new(self.spec["iceoryx2"]["prefix"])
        self.node = iox2.NodeBuilder.new().config(cfg).create(iox2.ServiceType.Ipc)
        self.drone_id = drone_id

    def port(self, template):
        return Port(self.node, self.spec, self.types, template)


class Heartbeat:
    """This process's status on graph/status (the launcher's supervision reads it)."""

    STARTING, READY, RUNNING, FINISHED, STOPPING = range(5)

    def __init__(self, graph, role):
        # Heartbeats never block (their readers poll them).
        self.tx = Publisher(graph.port("graph/status"), role, lockstep=False)
        self.role = role
        self.drone_id = graph.drone_id
        self.last = 0.0

    def publish(self, state, processed=0, rejected=0, notify=True):
        now = time.monotonic_ns()
        s = self.tx.port.payload(
            wall_ns=now,
            processed=processed,
            rejected=rejected,
            pid=os.getpid(),
            role=self.role,
            state=state,
            drone_id=self.drone_id,
        )
        self.tx.send(s, now, notify=notify)
        self.last = time.monotonic()

    def tick(self, state, processed, rejected):
        if time.monotonic() - self.last >= HEARTBEAT_PERIOD_S:
            self.publish(state, processed, rejected, notify=False)


def options(default_node):
    env = os.environ.get
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--name", default=env("ALTHOLD_GRAPH", "althold"), help="graph name")
    p.add_argument("--node", default=env("ALTHOLD_NODE", default_node), help="[[node]] name")
    p.add_argument(
        "--drone-id", type=int, default=int(env("ALTHOLD_DRONE_ID", "0")), help="drone id"
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        default=env("ALTHOLD_LOCKSTEP", "0") == "1",
        help="the graph runs in lockstep",
    )
    p.add_argument(
        "--althold", default=env("ALTHOLD_BIN", "althold"), help="the althold executable"
    )
    return p.parse_args()


def run_controller(default_node, controller):
    """Answers every request of the graph with `controller.step(y, y_r)` until SIGTERM/SIGINT.

    `controller.applied(u_prev)`, if defined, is told the thrust commanded at k-1 before
    `step` of sample k (whoever computed it), so that an integrator does not wind up."""
    opts = options(default_node)
    graph = Graph(opts.name, opts.drone_id, opts.althold)
    role = graph.roles["external"]
    requests = Subscriber(graph.port("gnc/{id}/ext/request"))
    proposals = Publisher(graph.port("gnc/{id}/ext/proposal"), role, opts.lockstep)
    Proposal = proposals.port.payload
    NodeName = dict(Proposal._fields_)["node"]
    name = opts.node.encode()
    node_name = NodeName(len=len(name), bytes=(ctypes.c_uint8 * len(NodeName().bytes))(*name))
    heartbeat = Heartbeat(graph, role)
    stop = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.append(True))
    heartbeat.publish(Heartbeat.READY)
    print(
        f"external controller {opts.node!r} ready on {requests_name(graph)} of graph "
        f"{opts.name!r} ({'lockstep' if opts.lockstep else 'real time'})",
        file=sys.stderr,
        flush=True,
    )
    answered = skipped = 0
    # A lockstep recording must not depend on the pid; real time uses it to tell a dead node.
    pid = 0 if opts.lockstep else os.getpid()
    applied = getattr(controller, "applied", None)
    while not stop:
        # Wake for the next sample or when the next beat is due, whichever comes first.
        requests.wait(max(0.001, heartbeat.last + HEARTBEAT_PERIOD_S - time.monotonic()))
        queued = requests.receive_all()
        if not opts.lockstep and len(queued) > 1:
            skipped += len(queued) - 1
            queued = queued[-1:]
        for stamp, r in queued:
            if applied is not None:
                applied(r.u_prev)
            u = float(controller.step(r, r.y_r_m))
            now = stamp.sent_ns if opts.lockstep else time.monotonic_ns()
            p = Proposal(seq=r.seq, u=u, pid=pid, drone_id=r.drone_id, node=node_name)
            proposals.send(p, now)
            answered += 1
        heartbeat.tick(Heartbeat.RUNNING, answered, skipped)
    heartbeat.publish(Heartbeat.STOPPING, answered, skipped)
    print(
        f"external controller {opts.node!r} stopped: answered {answered}, skipped {skipped}",
        file=sys.stderr,
        flush=True,
    )


def requests_name(graph):
    return next(
        s["name"] for s in graph.spec["services"] if s["template"] == "gnc/{id}/ext/request"
    )
