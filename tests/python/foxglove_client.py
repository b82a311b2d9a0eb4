"""A Foxglove WebSocket client (protocol foxglove.websocket.v1), for althold's live view.

    foxglove_client.py URL --topic TOPIC [--topic …] --seconds S [--stall] [--out FILE.json]

Connects (retrying until the server answers, so it can be started before the graph), reads the
server's channel advertisements, subscribes to TOPIC(s) and collects messages for S seconds.
Every message payload is decoded as JSON and validated against the JSON Schema its channel
advertised (the `jsonschema` package). Prints one JSON summary: per topic the number of messages,
the distinct `seq` values (when the payload has one), invalid payloads, and the advertised
topics. `--stall` subscribes and then never reads (a slow viewer), for benchmarks.
"""

import argparse
import asyncio
import json
import struct
import sys
import time

import jsonschema
import websockets

SUBPROTOCOL = "foxglove.websocket.v1"
MESSAGE_DATA = 0x01


async def connect(url, deadline):
    while True:
        try:
            return await websockets.connect(
                url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=2
            )
        except (OSError, websockets.exceptions.WebSocketException):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.05)


async def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("--topic", action="append", required=True)
    ap.add_argument("--seconds", type=float, required=True)
    ap.add_argument("--connect-timeout", type=float, default=60.0)
    ap.add_argument("--stall", action="store_true")
    ap.add_argument("--out")
    a = ap.parse_args()

    ws = await connect(a.url, time.monotonic() + a.connect_timeout)
    if ws.subprotocol != SUBPROTOCOL:
        sys.exit(f"server chose subprotocol {ws.subprotocol!r}")
    channels = {}  # id -> advertised channel
    subscribed = {}  # subscription id -> topic
    validators = {}
    result = {t: {"messages": 0, "seqs": [], "invalid": 0} for t in a.topic}
    server_info = None
    end = None
    while True:
        timeout = None if end is None else max(0.0, end - time.monotonic())
        if end is not None and timeout == 0.0:
            break
        try:
            msg = await asyncio.wait_for(ws.recv(), timeout=timeout if timeout else 30)
        except asyncio.TimeoutError:
            if end is None:
                sys.exit("no advertisement of the topics within 30 s")
            break
        except websockets.exceptions.ConnectionClosed:
            # The graph stopped: the run is over.
            break
        if isinstance(msg, str):
            m = json.loads(msg)
            op = m.get("op")
            if op == "serverInfo":
                server_info = m
            elif op == "advertise":
                new = []
                for ch in m["channels"]:
                    channels[ch["id"]] = ch
                    if ch["topic"] in a.topic and ch["topic"] not in subscribed.values():
                        sid = len(subscribed) + 1
                        subscribed[sid] = ch["topic"]
                        validators[sid] = jsonschema.Draft7Validator(json.loads(ch["schema"]))
                        new.append({"id": sid, "channelId": ch["id"]})
                if new:
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                if end is None and set(subscribed.values()) == set(a.topic):
                    end = time.monotonic() + a.seconds
                    if a.stall:
                        # Subscribed; now never read again until the time is up.
                        await asyncio.sleep(a.seconds)
                        break
            continue
        if msg[0] != MESSAGE_DATA:
            continue
        sid, _log_time = struct.unpack_from("<IQ", msg, 1)
        topic = subscribed.get(sid)
        if topic is None:
            continue
        r = result[topic]
        r["messages"] += 1
        try:
            payload = json.loads(msg[13:])
            validators[sid].validate(payload)
            if "seq" in payload:
                r["seqs"].append(payload["seq"])
            r["last"] = payload
        except (ValueError, jsonschema.ValidationError) as e:
            r["invalid"] += 1
            r.setdefault("errors", []).append(str(e)[:200])
    await ws.close()
    summary = {
        "server": (server_info or {}).get("name"),
        "capabilities": (server_info or {}).get("capabilities"),
        "topics": sorted(ch["topic"] for ch in channels.values()),
        "result": result,
    }
    text = json.dumps(summary)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)
    print(text)


asyncio.run(main())
