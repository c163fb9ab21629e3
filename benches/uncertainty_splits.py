#!/usr/bin/env python3
"""How much ranking each set of test recordings leaves room for (README, "Why recordings 27–36
rank worse").

Reads RUN/uncertainty_frames.csv, as `lieposenet eval --uncertainty --data runs/wide32 RUN`
writes it (test frames of recordings 5–36 of the built-in scan), for each RUN given, and prints
per set of recordings, as means over the runs:

- Spearman between √tr Σ_ρρ and the translation error, and √tr Σ_φφ and the rotation error
  (as `eval` computes them), and where it falls among random sets of as many recordings drawn
  from all of them;
- the sd of log error, against what one fixed Gaussian (the set's mean Σ) gives: a Gaussian
  error of fixed shape already spreads log|δ| by that much, so only the excess is variation in
  the error's size that an uncertainty could rank; the "ceiling" is the Spearman that a perfect
  predictor of that size would reach if the size were log-normal with that excess variance and
  the error Gaussian of fixed shape around it (a rough model, not a bound);
- the Spearman the scored Σ would reach if the errors were drawn from it (its own spread);
- the lag-5 autocorrelation of log error within recordings, and the Spearman within each
  recording (mean over the set's recordings);
- the share of log error's variance that lies between the set's recordings, and the Spearman
  between the recordings' median spread and median error;
and last, Spearman over random sets of ten recordings.

Needs numpy and scipy: python3 -m venv /tmp/pyv && /tmp/pyv/bin/pip install numpy scipy
Usage: uncertainty_splits.py runs/w32/s0 runs/w32/s1 ...
"""
import csv
import sys

import numpy as np
from scipy.stats import spearmanr

SETS = {"5-16": range(5, 17), "17-26": range(17, 27), "27-36": range(27, 37)}


def load(run):
    rows = [r for r in csv.DictReader(open(f"{run}/uncertainty_frames.csv")) if r["split"] == "test"]
    seq = np.array([int(r["seq"]) for r in rows])
    te = np.array([float(r["t_err_m"]) for r in rows])
    re = np.array([float(r["r_err_deg"]) for r in rows])
    sig = np.zeros((len(rows), 6, 6))
    for i in range(6):
        for j in range(i, 6):
            sig[:, i, j] = sig[:, j, i] = [float(r[f"sigma_{i}{j}"]) for r in rows]
    return seq, te, re, sig


def spread(sig):
    return (np.sqrt(np.trace(sig[:, :3, :3], axis1=1, axis2=2)),
            np.sqrt(np.trace(sig[:, 3:, 3:], axis1=1, axis2=2)))


def ceiling(v, rng, n=2000, reps=20):
    if v <= 0:
        return 0.0
    out = []
    for _ in range(reps):
        ls = rng.normal(0, np.sqrt(v), n)
        e = np.exp(ls) * np.linalg.norm(rng.normal(size=(n, 3)), axis=1)
        out.append(spearmanr(ls, e)[0])
    return float(np.mean(out))


def main(runs):
    rng = np.random.default_rng(0)
    acc = {k: [] for k in SETS}
    rand10, medians = [], {}
    for run in runs:
        seq, te, re, sig = load(run)
        st, sr = spread(sig)
        chol = np.linalg.cholesky(sig)
        recs = np.unique(seq)

        def ranked(mask):
            return spearmanr(st[mask], te[mask])[0], spearmanr(sr[mask], re[mask])[0]

        def random_sets(k):
            return [ranked(np.isin(seq, rng.choice(recs, k, replace=False))) for _ in range(400)]

        rand10 += random_sets(10)
        for name, recs_in in SETS.items():
            m = np.isin(seq, list(recs_in))
            obs = ranked(m)
            rand = np.array(random_sets(len(recs_in)))
            pct = [float(np.mean(rand[:, i] <= obs[i])) for i in range(2)]
            # One fixed Gaussian (the set's mean Σ): the log-spread of |δ| without any variation in size.
            d = rng.normal(size=(200000, 6)) @ np.linalg.cholesky(sig[m].mean(0)).T
            fixed = (np.std(np.log(np.linalg.norm(d[:, :3], axis=1))),
                     np.std(np.log(np.linalg.norm(d[:, 3:], axis=1))))
            sd = (np.std(np.log(te[m])), np.std(np.log(re[m])))
            excess = (sd[0] ** 2 - fixed[0] ** 2, sd[1] ** 2 - fixed[1] ** 2)
            # Errors drawn from each frame's own scored Σ: the ranking its own spread implies.
            own = []
            for _ in range(20):
                dd = np.einsum("nij,nj->ni", chol[m], rng.normal(size=(m.sum(), 6)))
                own.append((spearmanr(st[m], np.linalg.norm(dd[:, :3], axis=1))[0],
                            spearmanr(sr[m], np.linalg.norm(dd[:, 3:], axis=1))[0]))
            own = np.mean(own, 0)
            ac, within = [], []
            for q in recs_in:
                mq = seq == q
                ac.append([np.corrcoef(np.log(e[mq])[:-5], np.log(e[mq])[5:])[0, 1] for e in (te, re)])
                within.append(ranked(mq))
            # Between recordings: their share of log error's variance, and how Σ ranks their medians.
            share, between, med = [], [], []
            for e, sp in ((te, st), (re, sr)):
                le = np.log(e)
                share.append(np.var([le[seq == q].mean() for q in recs_in]) / np.var(le[m]))
                med.append([np.median(e[seq == q]) for q in recs_in])
                between.append(spearmanr([np.median(sp[seq == q]) for q in recs_in], med[-1])[0])
            acc[name].append([*obs, *pct, *sd, *fixed, *excess, *own, *np.mean(ac, 0),
                              *np.mean(within, 0), *share, *between])
            medians.setdefault(name, []).append(med[0])
    print(f"{len(runs)} runs; means over them (translation / rotation)")
    print("| recordings | Spearman | its percentile among random sets | sd of log error | "
          "one fixed Gaussian | excess variance | ceiling | Σ's own spread implies | "
          "lag-5 autocorrelation | Spearman within a recording | share of log error's variance "
          "between recordings | Spearman of the recordings' medians |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in SETS:
        a = np.array(acc[name])
        m, s = a.mean(0), a.std(0)
        ceil = (ceiling(m[8], rng), ceiling(m[9], rng))
        print(f"| {name} | {m[0]:.2f} ± {s[0]:.2f} / {m[1]:.2f} ± {s[1]:.2f} | {m[2]:.2f} / {m[3]:.2f} "
              f"| {m[4]:.3f} / {m[5]:.3f} | {m[6]:.3f} / {m[7]:.3f} | {m[8]:.3f} / {m[9]:.3f} "
              f"| {ceil[0]:.2f} / {ceil[1]:.2f} | {m[10]:.2f} / {m[11]:.2f} | {m[12]:.2f} / {m[13]:.2f} "
              f"| {m[14]:.2f} / {m[15]:.2f} | {m[16]:.2f} / {m[17]:.2f} | {m[18]:.2f} / {m[19]:.2f} |")
    for name, recs_in in SETS.items():
        med = np.mean(medians[name], 0)
        print(f"median translation error per recording, {name}: "
              + ", ".join(f"{q}: {v:.3f}" for q, v in zip(recs_in, med)))
    r = np.array(rand10)
    lo, hi = np.percentile(r, [5, 95], axis=0)
    print(f"\nrandom sets of 10 of the {len(recs)} recordings, 400 per run: Spearman {r[:, 0].mean():.2f} "
          f"(5–95 %: {lo[0]:.2f}–{hi[0]:.2f}) / {r[:, 1].mean():.2f} ({lo[1]:.2f}–{hi[1]:.2f}); "
          f"both ≥ 0.3 in {np.mean((r >= 0.3).all(1)):.0%} of them")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
