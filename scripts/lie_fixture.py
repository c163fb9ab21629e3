#!/usr/bin/env python3
"""Reference values for the Rust Lie geometry, from an independent library: Sophus (C++), via its
Python binding `sophuspy` 1.2.0 from PyPI.

Set up (numpy 2 makes sophuspy 1.2.0 crash, so pin numpy < 2):
    python3 -m venv .venv-lie && .venv-lie/bin/pip install "numpy<2" sophuspy==1.2.0
Run from the repo root:
    .venv-lie/bin/python scripts/lie_fixture.py
It writes tests/fixtures/lie_reference.json, read by tests/lie_reference.rs. CI never runs this.
(The committed fixture was made with Python 3.11, numpy 1.26.4, sophuspy 1.2.0. The PyPI wheel of
`liegroups` 0.11 installs without its module, so Sophus is the only independent library used.)

Sophus orders SE(3) tangents [upsilon, omega] (translation first) with upsilon = V(omega)^-1 t,
the same convention as ours ([rho, phi], rho = J_l^-1(phi) t). Matrices are stored row-major.
Angles cover [0, pi) uniformly plus cases within 1e-7 and 1e-4 of 0 and within 1e-4 of pi
(not closer than 1e-9 to pi, where log's branch, +-pi*axis, becomes a matter of rounding).
"""
import json
import math

import numpy as np
import sophuspy as sp

rng = np.random.default_rng(20240613)


def unit(v):
    return v / np.linalg.norm(v)


def angle(i):
    kind = i % 5
    if kind == 0:
        return rng.uniform(0.0, 1e-7)
    if kind == 1:
        return rng.uniform(1e-7, 1e-4)
    if kind == 2:
        return math.pi - rng.uniform(1e-9, 1e-4)
    return rng.uniform(0.0, math.pi)


def rotvec(i):
    return unit(rng.normal(size=3)) * angle(i)


def flat(m):
    return [float(x) for x in np.asarray(m).reshape(-1)]


N = 100
so3_exp, so3_log, se3_exp, se3_log, se3_compose = [], [], [], [], []
for i in range(N):
    phi = rotvec(i)
    so3_exp.append({"phi": flat(phi), "r": flat(sp.SO3.exp(phi).matrix())})

    # A rotation Sophus made; its log by Sophus.
    r = sp.SO3.exp(rotvec(i + 1)).matrix()
    so3_log.append({"r": flat(r), "phi": flat(sp.SO3(r).log())})

    xi = np.concatenate([rng.uniform(-3.0, 3.0, size=3), rotvec(i + 2)])
    se3_exp.append({"xi": flat(xi), "m": flat(sp.SE3.exp(xi).matrix())})

    m = sp.SE3.exp(np.concatenate([rng.uniform(-3.0, 3.0, size=3), rotvec(i + 3)])).matrix()
    se3_log.append({"m": flat(m), "xi": flat(sp.SE3(m).log())})

    a = sp.SE3.exp(np.concatenate([rng.uniform(-3, 3, size=3), rotvec(i + 4)]))
    b = sp.SE3.exp(np.concatenate([rng.uniform(-3, 3, size=3), rotvec(i)]))
    se3_compose.append({
        "a": flat(a.matrix()),
        "b": flat(b.matrix()),
        "ab": flat((a * b).matrix()),
        "a_inv": flat(a.inverse().matrix()),
    })

out = {
    "source": "sophuspy 1.2.0 (Sophus), numpy %s" % np.__version__,
    "so3_exp": so3_exp,
    "so3_log": so3_log,
    "se3_exp": se3_exp,
    "se3_log": se3_log,
    "se3_compose": se3_compose,
}
with open("tests/fixtures/lie_reference.json", "w") as f:
    json.dump(out, f, indent=0)
print("wrote tests/fixtures/lie_reference.json")
