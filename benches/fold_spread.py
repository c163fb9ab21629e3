#!/usr/bin/env python3
"""Does the spread of a `train --calibrate-folds 3` run's fold models rank the final run's test
errors, and can its scale be learnt from held-out recordings? (docs/uncertainty.md, "Tried and
not kept": the fold models' spread.)

For each test frame, d_k = log(μ⁻¹μ_k) is where fold model k puts the camera, seen from the final
run's prediction μ; J = (K−1)/K Σ_k d_k d_kᵀ is the delete-one-fold jackknife spread. Prints:

- Spearman of √tr J_ρρ against the translation error and of √tr J_φφ against the rotation
  error (the final run's), over the test frames;
- the 6-D coverage at 68.3 % and 95.4 % of Σ = C + J, C the second moment of the fold models'
  δ on the recordings each never saw (no fitted weight), and of C alone;
- with --nested: the same spread one level down, on the held-out recordings (fold model i
  against the models trained on one fold alone, RUN/only-J), ranked against fold model i's
  errors: what a fit of J's weight on held-out recordings would see;
- with --seed-run R2: the spread between the final run and R2 (the same run, another seed).

Input: predictions as `lieposenet predict --data SCENE --split test|train --checkpoint C` prints
them, in RUN/pred_{test,train}_{final,fold1,fold2,fold3}.json (and pred_train_only{1,2,3}.json
for --nested, pred_test_seed.json for --seed-run). Fold i held out recordings i and i + 3 (six
training recordings, as `train --calibrate-folds 3` deals them).
Needs numpy (benches/torch_venv.sh's venv has it).
Usage: fold_spread.py RUN [--nested] [--seed-run]
"""
import json
import sys

import numpy as np

CHI2_6 = (7.0406, 12.8490)  # χ²₆ quantiles at 68.27 % and 95.45 %


def rank(a):
    r = np.empty(len(a))
    r[np.argsort(a, kind="stable")] = np.arange(len(a))
    return r


def spearman(a, b):
    return np.corrcoef(rank(a), rank(b))[0, 1]


def rotation(q):
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def hat(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def se3_log(r, t):
    """[ρ, φ] of the rigid motion (r, t), as the crate's `Se3::log`."""
    th = np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    w = v * (0.5 if th < 1e-8 else th / (2 * np.sin(th)))
    wh = hat(w)
    v_inv = np.eye(3) - 0.5 * wh
    if th >= 1e-8:
        v_inv += (1 - th * np.sin(th) / (2 * (1 - np.cos(th)))) / th**2 * wh @ wh
    return np.concatenate([v_inv @ t, w])


def pose(e, prefix=""):
    return np.array(e[prefix + "translation"]), rotation(e[prefix + "quaternion_wxyz"])


def rel(a, b):
    """log(a⁻¹b)."""
    (ta, ra), (tb, rb) = a, b
    return se3_log(ra.T @ rb, ra.T @ (tb - ta))


def load(path):
    with open(path) as f:
        return json.load(f)


def deltas_and_spread(centre, members, factor):
    """Each frame's δ = log(μ⁻¹X) under the centre model and the members' spread about it."""
    d, j = [], []
    for i, c in enumerate(centre):
        mu = pose(c)
        d.append(rel(mu, pose(c, "true_")))
        ds = [rel(mu, pose(m[i])) for m in members]
        j.append(factor * sum((np.outer(x, x) for x in ds), np.zeros((6, 6))))
    return np.array(d), np.array(j)


def ranking(d, j):
    et, er = np.linalg.norm(d[:, :3], axis=1), np.linalg.norm(d[:, 3:], axis=1)
    st = np.trace(j[:, :3, :3], axis1=1, axis2=2)
    sr = np.trace(j[:, 3:, 3:], axis1=1, axis2=2)
    return spearman(st, et), spearman(sr, er)


def coverage(d, sigma):
    d2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(sigma), d)
    return tuple(100 * np.mean(d2 < q) for q in CHI2_6)


def held_out(run, name, recs):
    return [e for e in load(f"{run}/pred_train_{name}.json") if e["recording"] in recs]


def main():
    run = sys.argv[1]
    k = 3
    fin = load(f"{run}/pred_test_final.json")
    folds = [load(f"{run}/pred_test_fold{i}.json") for i in (1, 2, 3)]
    d, j = deltas_and_spread(fin, folds, (k - 1) / k)
    t, r = ranking(d, j)
    print(f"{run}: {len(d)} test frames; fold models' spread against the final run's errors: "
          f"Spearman t {t:.2f} / r {r:.2f}")
    # C: the fold models' δ on the recordings each never saw (their second moment).
    dh = np.concatenate([deltas_and_spread(held_out(run, f"fold{i}", (i, i + 3)), [], 1)[0]
                         for i in (1, 2, 3)])
    c = dh.T @ dh / len(dh)
    a68, a95 = coverage(d, np.broadcast_to(c, j.shape))
    b68, b95 = coverage(d, c + j)
    print(f"  6-D coverage 68.3 / 95.4 %: C alone {a68:.1f} / {a95:.1f}, C + J {b68:.1f} / {b95:.1f}")
    if "--nested" in sys.argv:
        dn, jn = [], []
        for i in (1, 2, 3):
            recs = (i, i + 3)
            members = [held_out(run, f"only{m}", recs) for m in (1, 2, 3) if m != i]
            x, y = deltas_and_spread(held_out(run, f"fold{i}", recs), members, 1 / 2)
            dn.append(x)
            jn.append(y)
        t, r = ranking(np.concatenate(dn), np.concatenate(jn))
        print(f"  held-out recordings, one level down: Spearman t {t:.2f} / r {r:.2f}")
    if "--seed-run" in sys.argv:
        ds, js = deltas_and_spread(fin, [load(f"{run}/pred_test_seed.json")], 1 / 2)
        t, r = ranking(ds, js)
        print(f"  spread between two seeds of the final run: Spearman t {t:.2f} / r {r:.2f}")


if __name__ == "__main__":
    main()
