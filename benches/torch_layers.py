#!/usr/bin/env python3
"""Per-layer breakdown beside PyTorch: reads `lieposenet bench --layers` JSON lines (stdin or a
file), times PyTorch's conv2d forward, backward-data and backward-weight on the same geometries
(aten.convolution_backward with one output mask at a time, the calls autograd makes), and prints
a Markdown table: milliseconds per call, times the number of layers of that geometry, with
the ratio PyTorch time / our time (> 1: we are faster).

    ./target/release/lieposenet bench --layers --size 128 171 --batch 32 --threads 2 > ours.jsonl
    .venv-torch/bin/python benches/torch_layers.py ours.jsonl --threads 2
"""
import argparse
import json
import sys

import torch

from torch_bench import conv_calls, median_secs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("ours", nargs="?", default="-")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--precision", choices=["fp32", "bf16"], default="fp32")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    src = sys.stdin if a.ours == "-" else open(a.ours)
    rows = [json.loads(l) for l in src if l.strip().startswith("{")]
    print(f"| layer (count) | algorithm | ours fwd / bwd-data / bwd-weight ms | PyTorch fwd / bwd-data / bwd-weight ms | ratio fwd / bwd-data / bwd-weight |")
    print("|---|---|---|---|---|")
    tot_o = [0.0, 0.0, 0.0]
    tot_t = [0.0, 0.0, 0.0]
    with torch.no_grad():
        for r in rows:
            n, ci, h, w, co, k, s, p = (r[x] for x in ("n", "c_in", "h", "w", "c_out", "k", "stride", "pad"))
            _, (fwd, bwd_data, bwd_weight) = conv_calls(n, ci, h, w, co, k, s, p, a.precision == "bf16")
            tt = [median_secs(fwd, a.reps),
                  median_secs(bwd_data, a.reps) if r["bwd_data_ms"] is not None else None,
                  median_secs(bwd_weight, a.reps)]
            tt = [None if t is None else t * 1e3 for t in tt]
            oo = [r["fwd_ms"], r["bwd_data_ms"], r["bwd_weight_ms"]]
            c = r["count"]
            for i in range(3):
                if oo[i] is not None:
                    tot_o[i] += c * oo[i]
                    tot_t[i] += c * tt[i]
            f = lambda v: "—" if v is None else f"{v:.1f}"
            ratio = lambda o, t: "—" if o is None else f"{t / o:.2f}×"
            print(f"| {r['shape']} ({c}) | {r['algo']} | {' / '.join(f(v) for v in oo)} | {' / '.join(f(v) for v in tt)} | "
                  f"{' / '.join(ratio(o, t) for o, t in zip(oo, tt))} |")
    so, st = sum(tot_o), sum(tot_t)
    print(f"| **whole network, all convolutions (ms × count)** | | {' / '.join(f'{v:.0f}' for v in tot_o)} (Σ {so:.0f}) | "
          f"{' / '.join(f'{v:.0f}' for v in tot_t)} (Σ {st:.0f}) | {' / '.join(f'{t / o:.2f}×' for o, t in zip(tot_o, tot_t))} (Σ {st / so:.2f}×) |")
    print(f"\ntorch {torch.__version__}, {a.threads} threads, batch {rows[0]['n'] if rows else '?'}")


if __name__ == "__main__":
    main()
