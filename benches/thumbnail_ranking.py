#!/usr/bin/env python3
"""How well does a frame's thumbnail distance to the nearest training thumbnail rank its error,
on held-out recordings and on the test recordings? (docs/uncertainty.md, "The image-novelty Σ":
the evidence the thumbnail was chosen on.)

For each run of `train --calibrate-folds 3` (six training recordings, fold i held out
recordings i and i + 3), prints per thumbnail variant:
- held: the mean over the three folds of Spearman(distance, error) on the fold's held-out
  recordings, the distance taken to the thumbnails of the fold's own training recordings and
  the error that of the fold model (translation / rotation);
- test: the same on the test recordings, against every training recording and the final run.

Variants: grey level as luma (L) or the mean of R, G, B (M); resampled by PIL's bilinear
(triangle) filter (bil) or a box filter (box); to G × 3G/4 cells. `lieposenet` computes L-bil-8.
Input: RUN/pred_{train,test}_final.json and RUN/pred_train_fold{1,2,3}.json, as
`lieposenet predict --data SCENE --split train|test --checkpoint C` prints them (see
fold_spread.py). Needs numpy and Pillow (benches/torch_venv.sh's venv has both).
Usage: thumbnail_ranking.py RUN [RUN …] [--variants L-bil-8,M-box-8,…]
"""
import sys

import numpy as np
from PIL import Image

from fold_spread import load, pose, rel, spearman


def thumbnail_fn(variant):
    grey, filt, g = variant.split("-")
    g = int(g)
    flt = {"bil": Image.BILINEAR, "box": Image.BOX}[filt]
    cache = {}

    def thumb(path):
        if path not in cache:
            im = Image.open(path).convert("RGB")
            if grey == "L":
                im = im.convert("L")
            else:
                im = Image.fromarray(np.asarray(im, dtype=np.float32).mean(2), mode="F")
            v = np.asarray(im.resize((g, g * 3 // 4), flt), dtype=np.float64).ravel()
            cache[path] = (v - v.mean()) / (v.std() + 1e-6)
        return cache[path]

    return thumb


def errors(preds):
    t = np.array([np.linalg.norm(np.subtract(e["translation"], e["true_translation"])) for e in preds])
    r = np.array([np.linalg.norm(rel(pose(e), pose(e, "true_"))[3:]) for e in preds])
    return t, r


def nearest(queries, bank):
    q, b = np.stack(queries), np.stack(bank)
    d2 = (q**2).sum(1)[:, None] + (b**2).sum(1)[None] - 2 * q @ b.T
    return np.sqrt(np.maximum(d2.min(1), 0))


def main():
    args = sys.argv[1:]
    variants = ["L-bil-8", "M-bil-8", "L-box-8", "M-box-8", "M-bil-16", "M-box-4"]
    if "--variants" in args:
        i = args.index("--variants")
        variants = args[i + 1].split(",")
        del args[i : i + 2]
    for variant in variants:
        thumb = thumbnail_fn(variant)
        cells = []
        for run in args:
            train = load(f"{run}/pred_train_final.json")
            test = load(f"{run}/pred_test_final.json")
            t, r = errors(test)
            d = nearest([thumb(e["image"]) for e in test], [thumb(e["image"]) for e in train])
            held = []
            for i in (1, 2, 3):
                out = (i, i + 3)
                fold = [e for e in load(f"{run}/pred_train_fold{i}.json") if e["recording"] in out]
                kept = [e for e in train if e["recording"] not in out]
                dh = nearest([thumb(e["image"]) for e in fold], [thumb(e["image"]) for e in kept])
                ht, hr = errors(fold)
                held.append((spearman(dh, ht), spearman(dh, hr)))
            h = np.mean(held, axis=0)
            cells.append(f"{run}: held {h[0]:.2f} / {h[1]:.2f}, test {spearman(d, t):.2f} / {spearman(d, r):.2f}")
        print(f"{variant}: " + "; ".join(cells))


if __name__ == "__main__":
    main()
