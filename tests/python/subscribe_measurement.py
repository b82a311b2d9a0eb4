"""Joins a running althold graph from Python using nothing but `althold graph --json` and the
PyPI iceoryx2 0.10 package: the ctypes structs, the iceoryx2 prefix and the QoS all come from the
spec (no size, offset or name is written here; `build_types` is the example node module's),
then every sample of drone/<id>/measurement is received until the publisher has been quiet for
a while.

usage: subscribe_measurement.py SPEC.json OUT.json
Prints "ready" once subscribed; writes [[seq, y_m bits as hex], ...] to OUT.json.
"""
import json
import os
import struct
import sys
import time

import iceoryx2 as iox2

# The ctypes structs come from the example node module, which checks each against the spec.
sys.path.insert(
    0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "examples", "python")
)
from althold_node import build_types  # noqa: E402


def main():
    spec = json.load(open(sys.argv[1]))
    out_path = sys.argv[2]
    types = build_types(spec)
    service = next(
        s for s in spec["services"] if s["template"] == "drone/{id}/measurement"
    )
    payload = types[service["payload"]]
    header = types[spec["user_header"]]
    q = service["qos"]

    iox2.set_log_level_from_env_or(iox2.LogLevel.Warn)
    cfg = iox2.config.default()
    cfg.global_cfg.prefix = iox2.FileName.new(spec["iceoryx2"]["prefix"])
    node = iox2.NodeBuilder.new().config(cfg).create(iox2.ServiceType.Ipc)
    svc = (
        node.service_builder(iox2.ServiceName.new(service["name"]))
        .publish_subscribe(payload)
        .user_header(header)
        .max_publishers(q["max_publishers"])
        .max_subscribers(q["max_subscribers"])
        .max_nodes(q["max_nodes"])
        .subscriber_max_buffer_size(q["subscriber_max_buffer_size"])
        .subscriber_max_borrowed_samples(q["subscriber_max_borrowed_samples"])
        .history_size(q["history_size"])
        .enable_safe_overflow(q["enable_safe_overflow"])
        .open()
    )
    sub = svc.subscriber_builder().history_request(0).create()
    print("ready", flush=True)

    got = []
    last = time.monotonic()
    started = last
    while True:
        sample = sub.receive()
        if sample is None:
            now = time.monotonic()
            # The graph stops: no sample for 2 s once some came (or 60 s without any).
            if now - last > (2.0 if got else 60.0):
                break
            time.sleep(0.005)
            continue
        m = sample.payload().contents
        stamp = sample.user_header().contents
        got.append([m.seq, struct.pack("<d", m.y_m).hex(), stamp.pub_seq])
        sample.delete()
        last = time.monotonic()
    json.dump(got, open(out_path, "w"))
    print(f"received {len(got)} samples in {time.monotonic() - started:.1f} s", flush=True)


if __name__ == "__main__":
    main()
