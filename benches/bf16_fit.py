"""Fits the bf16 direct convolution's cost (kernels/src/winograd/cost_model.rs,
`bf16_direct_ns`) to the lines of `cargo bench -p lieposenet-kernels --bench bf16_fit`, and
scores the choice it makes (bf16 direct where its cost in the model's units is below the f32
tile's modelled cost) against the fastest of the two per layer and pass.

    cargo bench -p lieposenet-kernels --bench bf16_fit > target/bf16_fit.txt
    .venv-torch/bin/python benches/bf16_fit.py target/bf16_fit.txt [more runs ...]

With several files, each timing is the fastest of the runs (the machine's quietest moment).
Model: ms = a · GFLOP + b · M weights (not in inference, which packs them once) + c · M input
values, least squares weighted by 1 / ms (relative error). Each pass's Winograd timings run at
their own ratio to the model's; the constants printed are the fit divided by the forward's
ratio, and the backward-data's factor is the ratio of the two ratios.
Each layer is scored (and weighted in the fit) by how many times ResNet34 runs it: 6, 7, 11 and
5 for layers 1-4, so the loss printed is per network pass. The constants in the code when the
bench ran (its bf16_model columns) are scored beside the new fit.
"""
import sys

import numpy as np

best = {}
for path in sys.argv[1:]:
    for line in open(path):
        p = line.split()
        if not p or not p[0].isdigit():
            continue
        key, vals = tuple(map(int, p[:4])), list(map(float, p[4:]))
        old = best.get(key)
        best[key] = vals if old is None else [
            min(a, b) if a == a and b == b else (a if a == a else b) for a, b in zip(old, vals)]

# (features, bf16 ms, winograd ms, winograd model ms, pass)
points = []
for (n, c, h, w), v in best.items():
    fl, bf, bi, wf, wi, mf, mi, bmf, bmi, bb, wb, mb, bmb = v
    # The implicit GEMM's multiplies (virtual columns: rows with one side's padding, whole
    # vectors, per image) where it runs (`conv::implicit_overhead`: at most 15 % dropped).
    over = -(-h * (w + 1) // 16) * 16 / (h * w)
    fl *= over if over <= 1.15 else 1.0
    feat = lambda weights: [fl / 1e9, weights * c * c * 9 / 1e6, n * c * h * w / 1e6]
    points += [(feat(1), bf, wf, mf, "fwd", (n, c, h, w), bmf),
               (feat(0), bi, wi, mi, "inf", (n, c, h, w), bmi),
               (feat(1), bb, wb, mb, "bwd", (n, c, h, w), bmb)]
# How many times ResNet34 runs each 3×3 stride-1 layer, by its channels.
COUNT = {64: 6, 128: 7, 256: 11, 512: 5}
fit = [p for p in points if p[1] == p[1]]
X = np.array([p[0] for p in fit])
y = np.array([p[1] for p in fit])
wt = np.sqrt([COUNT[p[5][1]] for p in fit])
coef, *_ = np.linalg.lstsq(X * (wt / y)[:, None], wt, rcond=None)
ratio = {}
for kind in ("fwd", "inf", "bwd"):
    r = [p[2] / p[3] for p in points if p[4] == kind and p[2] == p[2]]
    ratio[kind] = float(np.median(r))
rf = float(np.median([p[2] / p[3] for p in points if p[4] in ("fwd", "inf") and p[2] == p[2]]))
print(f"fit (ms per GFLOP, per M weights, per M input values): {coef}")
print(f"Winograd measured / modelled, median: forward and inference {rf:.3f}, "
      f"per pass {ratio}")
print(f"in the model's units: NS_PER_FLOP {coef[0] / rf * 1e-3:.6f}, "
      f"NS_PER_WEIGHT {coef[1] / rf:.3f}, NS_PER_INPUT {coef[2] / rf:.3f}; "
      f"backward-data factor {ratio['bwd'] / rf:.3f}")

def score(pick_of, show=False):
    """ms lost per network pass against the fastest per layer and pass, by the picks."""
    lost = kept = best_sum = 0.0
    for feat, mb_, mw, model, kind, (n, c, h, w), old in points:
        if mw != mw or mb_ != mb_:
            continue
        pick = pick_of(feat, model, kind, old)
        fastest, k = min(mb_, mw), COUNT[c]
        lost += k * ((mb_ if pick else mw) - fastest)
        kept += k * (mw - fastest)
        best_sum += k * fastest
        if show:
            print(f"{n:>2} {c:>3}@{h}x{w} {kind}: bf16 {mb_:6.2f} wino {mw:6.2f} -> "
                  f"{'bf16' if pick else 'wino'}{'' if pick == (old < model) else ' (changed)'}")
    return lost, kept, best_sum


new_pick = lambda feat, model, kind, old: float(np.dot(feat, coef)) / (
    ratio["bwd"] if kind == "bwd" else rf) < model
lost, kept, best_sum = score(new_pick, show=True)
old_lost, _, _ = score(lambda feat, model, kind, old: old < model)
print(f"per network pass (layers weighted by their count), against the fastest per layer and "
      f"pass, of {best_sum:.1f} ms: the new fit loses {lost:.1f}, the constants in the code "
      f"{old_lost:.1f}, f32 Winograd everywhere {kept:.1f}")
