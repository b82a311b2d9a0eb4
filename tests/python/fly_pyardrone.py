"""Flies `althold emulate-drone` with the PyPI client pyardrone (0.6.1): navdata_demo, takeoff,
PCMD gaz up then down, and checks that the demo altitude moves the way the model says and that
pyardrone's own checksum check passes on every navdata packet.

usage: fly_pyardrone.py HOST AT_PORT NAVDATA_PORT VIDEO_PORT
"""
import sys
import time

import pyardrone
from pyardrone import at
from pyardrone.navdata import NavDataClient

host, at_port, nav_port, video_port = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])

packets = {"ok": 0, "bad": 0}
original = NavDataClient.navdata_received


def counting(self, data):
    try:
        original(self, data)  # raises on a bad checksum or layout
    except Exception as e:
        packets["bad"] += 1
        print("navdata rejected by pyardrone:", repr(e), flush=True)
        return
    packets["ok"] += 1


NavDataClient.navdata_received = counting

drone = pyardrone.ARDrone(host=host, at_port=at_port, navdata_port=nav_port, video_port=video_port)
try:
    assert drone.navdata_ready.wait(5), "no navdata"
    drone.send(at.CONFIG("general:navdata_demo", True))
    deadline = time.time() + 5
    while not hasattr(drone.navdata, "demo"):
        assert time.time() < deadline, "no demo navdata after CONFIG navdata_demo"
        time.sleep(0.02)
    assert drone.state.navdata_demo_mask
    drone.send(at.CTRL(5, 0))
    drone.takeoff()
    deadline = time.time() + 5
    while not drone.state.fly_mask:
        assert time.time() < deadline, "not flying after takeoff"
        time.sleep(0.02)

    def hold(seconds, **move):
        end = time.time() + seconds
        while time.time() < end:
            drone.move(**move)
            time.sleep(0.03)

    a0 = drone.navdata.demo.altitude
    hold(3.0, up=0.5)
    a1 = drone.navdata.demo.altitude
    hold(3.0, down=0.5)
    a2 = drone.navdata.demo.altitude
    print(f"altitude {a0} mm -> up 0.5 for 3 s -> {a1} mm -> down 0.5 for 3 s -> {a2} mm", flush=True)
    assert a1 > a0 + 300, "gaz 0.5 up must climb (the model: thrust -> vertical speed)"
    assert a2 < a1 - 300, "gaz 0.5 down must descend"
    drone.land()
    deadline = time.time() + 5
    while drone.state.fly_mask:
        assert time.time() < deadline, "still flying after land"
        time.sleep(0.02)
finally:
    drone.close()

print(f"navdata packets: {packets['ok']} passed pyardrone's checks, {packets['bad']} failed", flush=True)
assert packets["bad"] == 0, "every packet must pass pyardrone's checksum check"
assert packets["ok"] > 50, "demo packets at 65 ms for the ~6 s flight"
print("ok")
