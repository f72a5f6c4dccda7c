#!/usr/bin/python3
"""Independent implementation of the paper's IBVS formulas (numpy), used to
cross-check `deep_ibvs law`.

Reads the same JSON lines as `deep_ibvs law` on stdin and prints one JSON
line per input with `camera_twist`, `body_twist`, `error_norm` and
`condition_number`. Written from the formulas (DESIGN section 3 and the
paper, eqs. 1-4), not from the Rust code: numpy's SVD pinv, an SVD-nullspace
homography, and the adjoint built from its definition.
"""
import json
import sys

import numpy as np


def rpy_to_matrix(r, p, y):
    """ZYX: R = Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def interaction(xs, ys, zs):
    rows = []
    for x, y, z in zip(xs, ys, zs):
        rows.append([-1 / z, 0, x / z, x * y, -(1 + x * x), y])
        rows.append([0, -1 / z, y / z, 1 + y * y, -x * y, -x])
    return np.array(rows)


def plane_depths(xs, ys, w, h):
    """Depths of the corners of a w x h planar target from a DLT homography."""
    model = [(-w / 2, -h / 2), (w / 2, -h / 2), (w / 2, h / 2), (-w / 2, h / 2)]
    a = []
    for (X, Y), x, y in zip(model, xs, ys):
        a.append([X, Y, 1, 0, 0, 0, -x * X, -x * Y, -x])
        a.append([0, 0, 0, X, Y, 1, -y * X, -y * Y, -y])
    _, _, vt = np.linalg.svd(np.array(a))
    hm = vt[-1].reshape(3, 3)
    scale = 2.0 / (np.linalg.norm(hm[:, 0]) + np.linalg.norm(hm[:, 1]))
    hm = hm * scale
    if hm[2, 2] < 0:
        hm = -hm
    r1, r2, t = hm[:, 0], hm[:, 1], hm[:, 2]
    u, _, vt = np.linalg.svd(np.column_stack([r1, r2, np.cross(r1, r2)]))
    rot = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    return [float((rot @ np.array([X, Y, 0.0]) + t)[2]) for X, Y in model]


def solve(req):
    fx, fy, cx, cy = req["fx"], req["fy"], req["cx"], req["cy"]
    s = [((u - cx) / fx, (v - cy) / fy) for u, v in req["corners"]]
    sd = [((u - cx) / fx, (v - cy) / fy) for u, v in req["desired"]]
    xs, ys = [p[0] for p in s], [p[1] for p in s]
    xd, yd = [p[0] for p in sd], [p[1] for p in sd]

    def as4(d):
        return [float(d)] * 4 if isinstance(d, (int, float)) else [float(v) for v in d]

    if "target_size" in req:
        w, h = req["target_size"]
        z = as4(req["depth"]) if "depth" in req else plane_depths(xs, ys, w, h)
        zd = as4(req["desired_depth"]) if "desired_depth" in req else plane_depths(xd, yd, w, h)
    else:
        z = as4(req["depth"])
        zd = as4(req.get("desired_depth", req["depth"]))

    kind = req.get("interaction", "current")
    lc, ld = interaction(xs, ys, z), interaction(xd, yd, zd)
    L = {"current": lc, "desired": ld, "mean": 0.5 * (lc + ld)}[kind]
    e = np.array([c for p in sd for c in p]) - np.array([c for p in s for c in p])
    g = req.get("gain", 0.1)
    if isinstance(g, dict):
        span = g["at_zero"] - g["at_infinity"]
        lam = span * np.exp(-g["slope_at_zero"] * np.max(np.abs(e)) / span) + g["at_infinity"]
    else:
        lam = g
    vc = lam * np.linalg.pinv(L) @ e

    # bT_c, then cT_b = inverse, then the adjoint [R, [t]x R; 0, R] of cT_b.
    tf = req.get("camera_to_body", {"xyz": [0.1, 0, 0], "rpy": [-np.pi / 2, 0, -np.pi / 2]})
    r_bc = rpy_to_matrix(*tf["rpy"])
    t_bc = np.array(tf["xyz"], dtype=float)
    r_cb = r_bc.T
    t_cb = -r_cb @ t_bc
    tx = np.array([[0, -t_cb[2], t_cb[1]], [t_cb[2], 0, -t_cb[0]], [-t_cb[1], t_cb[0], 0]])
    ad = np.block([[r_cb, tx @ r_cb], [np.zeros((3, 3)), r_cb]])
    cols = ad[:, [0, 1, 2, 5]]  # body vx, vy, vz, wz
    q = lam * np.linalg.pinv(L @ cols) @ e
    sv = np.linalg.svd(L, compute_uv=False)
    return {
        "camera_twist": vc.tolist(),
        "body_twist": q.tolist(),
        "error_norm": float(np.linalg.norm(e)),
        "condition_number": float(sv.max() / sv.min()),
    }


for line in sys.stdin:
    if line.strip():
        print(json.dumps(solve(json.loads(line))))
