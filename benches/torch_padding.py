#!/usr/bin/env python3
"""Whether PyTorch's (oneDNN's) bf16 convolution skips the taps that fall on zero padding: each
3×3 stride-1 layer of ResNet34 at 128×171, batch 32, timed twice with the same output size and
the same nominal multiplies, once padded (the network's layer) and once on an input two pixels
larger without padding. Where the padded call is faster by about the share of taps that fall on
the padding, those taps are not computed. bf16 channels_last operands (what autocast hands the
convolution), one thread by default.

    .venv-torch/bin/python benches/torch_padding.py [--threads 1]
"""
import argparse
import time

import torch


def median_ms(n, c, h, w, pad, reps=15):
    x = torch.randn(n, c, h, w).to(torch.bfloat16).to(memory_format=torch.channels_last)
    wt = torch.randn(c, c, 3, 3).to(torch.bfloat16)
    with torch.no_grad():
        for _ in range(3):
            torch.nn.functional.conv2d(x, wt, padding=pad)
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            torch.nn.functional.conv2d(x, wt, padding=pad)
            ts.append(time.perf_counter() - t)
    ts.sort()
    return ts[len(ts) // 2] * 1e3


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", type=int, default=32)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print("| layer | padded ms | unpadded, same output, ms | padded / unpadded | taps on the input | output rows' taps on the input |")
    print("|---|---|---|---|---|---|")
    for c, oh, ow in [(64, 32, 43), (128, 16, 22), (256, 8, 11), (512, 4, 6)]:
        p = median_ms(a.batch, c, oh, ow, 1)
        u = median_ms(a.batch, c, oh + 2, ow + 2, 0)
        taps = (3 * oh - 2) * (3 * ow - 2) / (9 * oh * ow)
        rows = (3 * oh - 2) / (3 * oh)
        print(f"| 3×3/1 {c}→{c} at {oh}×{ow} | {p:.2f} | {u:.2f} | {p / u:.3f} | {taps:.3f} | {rows:.3f} |")
    print(f"\ntorch {torch.__version__}, {a.threads} thread(s), batch {a.batch}")


if __name__ == "__main__":
    main()
