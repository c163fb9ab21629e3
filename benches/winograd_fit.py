"""Fits the cost model's factor for the 16-tile Winograd transforms (kernels/src/winograd/
cost_model.rs, `WIDE_TRANSFORM_FACTOR`) to the lines of `cargo bench -p lieposenet-kernels
--bench winograd_fit`, holding the model's other constants (fitted on 8-tile transforms), and
scores `choose` on the same timings.

    LIEPOSENET_WINOGRAD=off cargo bench -p lieposenet-kernels --bench winograd_fit > target/winograd_fit_1.txt
    .venv-torch/bin/python benches/winograd_fit.py target/winograd_fit_*.txt

With several files, each timing is the fastest of the runs. Model: ms = s · (gemm + weights +
data · (f where the 16-tile build runs, else 1)), s the machine's speed against the model's,
least squares weighted by 1 / ms (relative error), linear in s and s · f. Scores: per network
pass (each layer weighted by how many times ResNet34 runs it: 6, 7, 11, 5), the ms lost
against the fastest method per layer and pass, by the choice in the file (`choose` as built)
and by the cheapest modelled method under the fitted factor (inference's bound on the
transformed weights' size left out of both).
"""
import sys

import numpy as np

COUNT = {64: 6, 128: 7, 256: 11, 512: 5}
best = {}
for path in sys.argv[1:]:
    for line in open(path):
        p = line.split()
        if not p or p[0] == "#":
            continue
        key = (int(p[0]), int(p[1]), int(p[2]), int(p[3]), p[4], p[5])
        vals = [float(v) for v in p[6:]]
        old = best.get(key)
        best[key] = vals if old is None or vals[0] < old[0] else old

wino = [(k, v) for k, v in best.items() if k[5] != "direct"]
X = np.array([[v[1] + v[3] + (0 if v[4] else v[2]), v[2] if v[4] else 0.0] for _, v in wino])
y = np.array([v[0] for _, v in wino])
(s, u), *_ = np.linalg.lstsq(X / y[:, None], np.ones_like(y), rcond=None)
f = u / s
print(f"speed against the model s = {s:.3f}; WIDE_TRANSFORM_FACTOR = {f:.3f}")
res = lambda pred: np.median(np.abs(pred / y - 1))
old_pred = s * np.array([v[1] + v[2] + v[3] for _, v in wino])
print(f"median |error| of the Winograd timings: factor 1 (scale fitted alone) "
      f"{res(old_pred * np.median(y / old_pred) / s):.3f}, fitted {res(X @ [s, u]):.3f}")
direct = [(k, v) for k, v in best.items() if k[5] == "direct"]
print("direct measured / (s · modelled), median per pass: " + ", ".join(
    f"{ps} {np.median([v[0] / (s * v[5]) for k, v in direct if k[4] == ps]):.2f}"
    for ps in ("fwd", "bwd-d", "bwd-w", "inf")))

groups = {}
for k, v in best.items():
    groups.setdefault(k[:5], {})[k[5]] = v
model = lambda m, v: v[5] if m == "direct" else v[1] + v[3] + v[2] * (f if v[4] else 1.0)
lost_file = lost_new = total = 0.0
for (n, c, h, w, ps), ms in groups.items():
    fastest = min(v[0] for v in ms.values())
    chosen = [m for m, v in ms.items() if v[6] == 1] or ["direct"]
    pick = min(ms, key=lambda m: model(m, ms[m]))
    k = COUNT[c]
    total += k * fastest
    lost_file += k * (ms[chosen[0]][0] - fastest)
    lost_new += k * (ms[pick][0] - fastest)
    top = min(ms, key=lambda m: ms[m][0])
    print(f"{n:>2} {c:>3}@{h}x{w} {ps:<5} fastest {top:<6} {fastest:7.3f}  chosen {chosen[0]:<6} "
          f"{ms[chosen[0]][0]:7.3f}  refit {pick:<6} {ms[pick][0]:7.3f}")
print(f"per network pass, of {total:.1f} ms at the fastest: `choose` as built loses "
      f"{lost_file:.1f}, the cheapest modelled with the fitted factor {lost_new:.1f}")
