"""A minimal althold controller node written from docs/node-protocol.md and `althold graph --json`
alone (it does not import examples/python/althold_node.py): every rule number it follows is named.

    python3 minimal_node.py [--break RULE]

`--break` makes it break one rule on purpose, for the test that `althold node check` names it:
never-ready (S3), history (S4), hold (A3), nan (A2), late (T1), pid (T2), eintr (X2).
"""

import ctypes
import json
import os
import signal
import subprocess
import sys
import time

import iceoryx2 as iox2

BREAK = sys.argv[sys.argv.index("--break") + 1] if "--break" in sys.argv else None

# S1: everything comes from the environment.
env = os.environ
GRAPH, NODE = env["ALTHOLD_GRAPH"], env["ALTHOLD_NODE"]
DRONE = int(env["ALTHOLD_DRONE_ID"])
LOCKSTEP = env["ALTHOLD_LOCKSTEP"] == "1"
spec = json.loads(
    subprocess.run(
        [env["ALTHOLD_BIN"], "graph", "--json", "--name", GRAPH, "--drone-id", str(DRONE),
         "--config", env["ALTHOLD_CONFIG"]],
        check=True, capture_output=True, text=True,
    ).stdout
)
protocol = spec["node_protocol"]
assert protocol["version"] == 1, protocol["version"]

# W2: ctypes structs from the layouts, checked.
PRIM = {"u8": ctypes.c_uint8, "u32": ctypes.c_uint32, "i32": ctypes.c_int32,
        "u64": ctypes.c_uint64, "f64": ctypes.c_double}
structs = {}


def struct(name):
    if name not in structs:
        fields = []
        for f in spec["types"][name]["fields"]:
            t = PRIM[f["type"]] if f["type"] in PRIM else struct(f["type"])
            fields.append((f["name"], t * f["count"] if "count" in f else t))
        # W2: the JSON's type name is the iceoryx2 type name (Python: a `type_name()` method).
        cls = type(name.replace("::", "_"), (ctypes.Structure,),
                   {"_fields_": fields, "type_name": staticmethod(lambda n=name: n)})
        assert ctypes.sizeof(cls) == spec["types"][name]["size"], name
        structs[name] = cls
    return structs[name]


def service(template):
    return next(s for s in spec["services"] if s["template"] == template)


# W1: the graph's prefix, every QoS value of the table.
cfg = iox2.config.default()
cfg.global_cfg.prefix = iox2.FileName.new(spec["iceoryx2"]["prefix"])
node = iox2.NodeBuilder.new().config(cfg).create(iox2.ServiceType.Ipc)
Stamp = struct(spec["user_header"])
ROLE = next(r["id"] for r in spec["roles"] if r["name"] == "external")


def open_port(template):
    s = service(template)
    q, e = s["qos"], s["event_service"]
    name = iox2.ServiceName.new(s["name"])
    pubsub = (
        node.service_builder(name).publish_subscribe(struct(s["payload"])).user_header(Stamp)
        .max_publishers(q["max_publishers"]).max_subscribers(q["max_subscribers"])
        .max_nodes(q["max_nodes"]).subscriber_max_buffer_size(q["subscriber_max_buffer_size"])
        .subscriber_max_borrowed_samples(q["subscriber_max_borrowed_samples"])
        .history_size(q["history_size"]).enable_safe_overflow(q["enable_safe_overflow"])
        .open_or_create()
    )
    event = (
        node.service_builder(name).event().event_id_max_value(e["event_id_max_value"])
        .max_notifiers(e["max_notifiers"]).max_listeners(e["max_listeners"])
        .max_nodes(e["max_nodes"]).open_or_create()
    )
    return s, pubsub, event


def publisher(port, blocking):
    s, pubsub, event = port
    strategy = (iox2.BackpressureStrategy.RetryUntilDelivered if blocking
                else iox2.BackpressureStrategy.DiscardData)
    pub = (pubsub.publisher_builder().backpressure_strategy(strategy)
           .max_loaned_samples(s["qos"]["publisher_max_loaned_samples"]).create())
    return pub, event.notifier_builder().create(), [0]


def send(tx, payload, sent_ns, notify=True):
    pub, notifier, count = tx
    sample = pub.loan_uninit()
    stamp = Stamp(sent_ns=sent_ns, pub_seq=count[0], role=ROLE)  # W3
    ctypes.memmove(sample.user_header_ptr, ctypes.byref(stamp), ctypes.sizeof(stamp))
    sample.write_payload(payload).send()
    count[0] += 1
    if notify:  # W4: samples are notified, heartbeats not
        notifier.notify()


status_port = open_port("graph/status")
status_tx = publisher(status_port, blocking=False)
Status = struct(service("graph/status")["payload"])
req_port = open_port("gnc/{id}/ext/request")
# S4: no history (the broken one takes all the publisher has).
history = service("gnc/{id}/ext/request")["qos"]["history_size"] if BREAK == "history" else 0
requests = req_port[1].subscriber_builder().history_request(history).create()
listener = req_port[2].listener_builder().create()
prop_port = open_port("gnc/{id}/ext/proposal")
proposals = publisher(prop_port, blocking=LOCKSTEP)
Proposal = struct(service("gnc/{id}/ext/proposal")["payload"])
NodeName = dict(Proposal._fields_)["node"]
name_bytes = NODE.encode()
node_name = NodeName(len=len(name_bytes), bytes=(ctypes.c_uint8 * len(NodeName().bytes))(*name_bytes))

stop = []
for sig in (signal.SIGTERM, signal.SIGINT):  # X1
    signal.signal(sig, lambda *_: stop.append(True))

answered = skipped = 0
last_beat = 0.0


def beat(state):  # H1-H3
    global last_beat
    now = time.monotonic_ns()
    send(status_tx, Status(wall_ns=now, processed=answered, rejected=skipped, pid=os.getpid(),
                           role=ROLE, state=state, drone_id=DRONE), now, notify=False)
    last_beat = time.monotonic()


states = protocol["states"]
period = protocol["heartbeat_period_ms"] / 1000.0
# S3: ready once every port is open (the broken one stays STARTING).
beat(states["starting"] if BREAK == "never-ready" else states["ready"])
held = []
while not stop:
    try:
        listener.timed_wait(iox2.Duration.from_secs_f64(max(0.001, last_beat + period - time.monotonic())))
    except iox2.ListenerWaitError:
        if BREAK == "eintr":  # X2 broken: an interrupted wait taken for a stop
            break
    queued = []
    while True:
        sample = requests.receive()
        if sample is None:
            break
        r = type(sample.payload().contents).from_buffer_copy(sample.payload().contents)
        st = type(sample.user_header().contents).from_buffer_copy(sample.user_header().contents)
        if BREAK == "hold":  # A3 broken: samples kept, never released
            held.append(sample)
        else:
            sample.delete()
        queued.append((st, r))
    if not LOCKSTEP and len(queued) > 1:  # T1: only the newest
        skipped += len(queued) - 1
        queued = queued[-1:]
    for st, r in queued:
        if BREAK == "late":  # T1 broken
            time.sleep(0.03)
        u = max(-1.0, min(1.0, 0.8 * (r.y_r_m - r.y_m)))  # A1, A2
        if BREAK == "nan" and r.seq % 10 == 0:  # A2 broken: a NaN for finite inputs
            u = float("nan")
        real_pid = BREAK == "pid" or not LOCKSTEP
        sent_ns = st.sent_ns if LOCKSTEP else time.monotonic_ns()  # T1, T2
        send(proposals, Proposal(seq=r.seq, u=u, pid=os.getpid() if real_pid else 0,
                                 drone_id=r.drone_id, node=node_name), sent_ns)
        answered += 1
    if time.monotonic() - last_beat >= period and BREAK != "never-ready":
        beat(states["running"])
    elif BREAK == "never-ready" and time.monotonic() - last_beat >= period:
        beat(states["starting"])
beat(states["stopping"])
# X1: drop the node before exiting, so nothing of it stays behind.
del requests, listener, proposals, status_tx, req_port, prop_port, status_port, held
del node
