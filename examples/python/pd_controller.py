"""A PD controller on altitude, in the loop of an althold graph as external controller `pd`.

    python3 -m venv target/pyenv && target/pyenv/bin/pip install iceoryx2==0.10.0
    cargo build --release -p althold
    target/release/althold up --name demo \
        --node pd="target/pyenv/bin/python examples/python/pd_controller.py"
    target/release/althold switch ext:pd --name demo      # in another terminal

The same PD as examples/rust/pd_controller.rs. `--sleep-ms N` makes it sleep N ms per sample
(a controller too slow for its deadline: the bank answers with its fallback).
"""

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import althold_node  # noqa: E402


class Pd:
    """u(k) = u_hover + kp e(k) + kd (e(k) - e(k-1)) / Ts, with e = y_r - y."""

    def __init__(self, kp=0.8, kd=0.02, ts_s=0.065, u_hover=0.0, sleep_s=0.0):
        self.kp, self.kd, self.ts_s, self.u_hover = kp, kd, ts_s, u_hover
        self.sleep_s = sleep_s
        self.last_error = None

    def step(self, y, y_r):
        if self.sleep_s:
            time.sleep(self.sleep_s)
        error = y_r - y.y_m
        # No derivative kick on the first sample.
        rate = 0.0 if self.last_error is None else (error - self.last_error) / self.ts_s
        self.last_error = error
        return max(-1.0, min(1.0, self.u_hover + self.kp * error + self.kd * rate))


if __name__ == "__main__":
    sleep_ms = 0.0
    if "--sleep-ms" in sys.argv:
        i = sys.argv.index("--sleep-ms")
        sleep_ms = float(sys.argv[i + 1])
        del sys.argv[i : i + 2]
    althold_node.run_controller("pd", Pd(sleep_s=sleep_ms / 1000.0))
