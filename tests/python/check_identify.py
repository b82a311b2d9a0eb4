"""The estimator of `althold identify` recomputed with numpy from the flight's CSV export.

Usage: check_identify.py CSV_DIR D  — prints {"naive_theta1", "naive_theta2",
"iv_theta1", "iv_theta2", "samples"} as JSON: the first pass by numpy's lstsq, the second by two-stage least
squares (lstsq for the projection), on the rows and regressors althold's docs describe
(recorder/analysis/src/identify.rs).
"""
import csv
import json
import math
import sys

import numpy as np

GROUND_M = 0.1
NOOP = 1


def main(csv_dir, d):
    meas, sent = {}, {}
    for r in csv.DictReader(open(f"{csv_dir}/gnc_0_measurement.csv")):
        meas.setdefault(int(r["seq"]), (float(r["y_m"] or "nan"), float(r["vz_m_s"] or "nan")))
    for r in csv.DictReader(open(f"{csv_dir}/gnc_0_command.csv")):
        u = float(r["u"] or "nan")
        if int(r["flags"]) & NOOP == 0 and math.isfinite(u):
            sent.setdefault(int(r["seq"]), u)
    first_air = min(k for k, (y, _) in meas.items() if y > GROUND_M)
    before = [k for k in sent if k <= first_air]
    first_cmd = max(before) if before else min(k for k in sent if k >= first_air)
    k0 = max(first_air, first_cmd)
    n = max(meas) - k0 + 1
    y, vz, u = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    held = sent[max(before)] if before and max(before) <= k0 else np.nan
    for i in range(n):
        k = k0 + i
        held = sent.get(k, held)
        u[i] = held
        if k in meas and meas[k][0] > GROUND_M:
            y[i], vz[i] = meas[k]
    ok = lambda i: math.isfinite(y[i]) and math.isfinite(vz[i])
    rows = [
        i
        for i in range(max(d, 3) + 1, n)
        if all(ok(i - j) for j in range(4)) and math.isfinite(u[i - d]) and math.isfinite(u[i - d - 1])
    ]
    r = np.array(rows)
    phi = np.column_stack([y[r - 1], vz[r - 1], u[r - d]])
    x = np.column_stack([y[r], vz[r]])
    z = np.column_stack([y[r - 2], vz[r - 2], u[r - d], y[r - 3], vz[r - 3], u[r - d - 1]])
    naive = np.linalg.lstsq(phi, x, rcond=None)[0]
    fitted = z @ np.linalg.lstsq(z, phi, rcond=None)[0]
    iv = np.linalg.lstsq(fitted, x, rcond=None)[0]
    print(json.dumps({
        "samples": len(rows),
        "naive_theta1": naive[:, 0].tolist(),
        "naive_theta2": naive[:, 1].tolist(),
        "iv_theta1": iv[:, 0].tolist(),
        "iv_theta2": iv[:, 1].tolist(),
    }))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
