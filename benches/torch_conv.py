"""PyTorch counterpart of kernels/benches/conv.rs: conv2d forward, backward-data and
backward-weight GFLOP/s on every distinct ResNet34 conv shape at a 128x171 input,
plus a 1024^3 matmul, with 2 threads.

Set up a venv and run from the repo root:
    python3 -m venv .venv-torch && .venv-torch/bin/pip install torch
    .venv-torch/bin/python benches/torch_conv.py
Env: BENCH_BATCH (default 8), BENCH_SECS per kernel (default 0.3), BENCH_THREADS (default 2).
"""
import os

import torch

from torch_bench import conv_calls, median_secs

torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "2")))
BATCH = int(os.environ.get("BENCH_BATCH", "8"))
SECS = float(os.environ.get("BENCH_SECS", "0.3"))

# (name, c_in, h, w, c_out, k, stride, pad): same order as the Rust bench.
SHAPES = [
    ("stem 7x7/2 3->64", 3, 128, 171, 64, 7, 2, 3),
    ("l1 3x3/1 64", 64, 32, 43, 64, 3, 1, 1),
    ("l2 3x3/2 64->128", 64, 32, 43, 128, 3, 2, 1),
    ("l2 ds 1x1/2 64->128", 64, 32, 43, 128, 1, 2, 0),
    ("l2 3x3/1 128", 128, 16, 22, 128, 3, 1, 1),
    ("l3 3x3/2 128->256", 128, 16, 22, 256, 3, 2, 1),
    ("l3 ds 1x1/2 128->256", 128, 16, 22, 256, 1, 2, 0),
    ("l3 3x3/1 256", 256, 8, 11, 256, 3, 1, 1),
    ("l4 3x3/2 256->512", 256, 8, 11, 512, 3, 2, 1),
    ("l4 ds 1x1/2 256->512", 256, 8, 11, 512, 1, 2, 0),
    ("l4 3x3/1 512", 512, 4, 6, 512, 3, 1, 1),
]


def main():
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, batch {BATCH}, input 128x171")
    a = torch.rand(1024, 1024)
    b = torch.rand(1024, 1024)
    t = median_secs(lambda: torch.mm(a, b), secs=SECS)
    print(f"matmul 1024^3: {2 * 1024**3 / t / 1e9:.1f} GFLOP/s")
    print(f"{'shape':<22} {'GFLOP':>7} {'fwd':>9} {'bwd-data':>9} {'bwd-wt':>9}")
    tot = [0.0, 0.0, 0.0]
    tot_flops = 0.0
    with torch.no_grad():
        for name, ci, h, w, co, k, s, p in SHAPES:
            y, calls = conv_calls(BATCH, ci, h, w, co, k, s, p)
            oh, ow = y.shape[2], y.shape[3]
            flops = 2.0 * BATCH * co * oh * ow * ci * k * k
            ts = [median_secs(f, secs=SECS) for f in calls]
            tot_flops += flops
            for i in range(3):
                tot[i] += ts[i]
            g = [flops / t / 1e9 for t in ts]
            print(f"{name:<22} {flops / 1e9:>7.3f} {g[0]:>9.1f} {g[1]:>9.1f} {g[2]:>9.1f}   GFLOP/s")
    g = [tot_flops / t / 1e9 for t in tot]
    print(f"{'all shapes':<22} {tot_flops / 1e9:>7.3f} {g[0]:>9.1f} {g[1]:>9.1f} {g[2]:>9.1f}   GFLOP/s (sum of flops / sum of times)")


if __name__ == "__main__":
    main()
