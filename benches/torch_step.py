#!/usr/bin/env python3
"""PyTorch counterpart of the Rust train-step / inference throughput benches.

Venv (once):
    python3 -m venv .venv-torch && .venv-torch/bin/pip install torch torchvision safetensors numpy
Run from the repository root, e.g.:
    .venv-torch/bin/python benches/torch_step.py --size 64 85 --batch 32 --threads 2

Model: torchvision resnet18/34 backbone, fc = Linear(512, hidden) -> ReLU -> pose_head =
Linear(hidden, outputs) (the same network as the Rust side). A train step is
zero_grad + forward (train mode, BN batch stats) + MSE on the outputs + backward + Adam step, on a
fixed random batch; inference is forward under torch.no_grad() in eval mode. Both are timed after
2 warm-up iterations. Prints one JSON line.
"""

import argparse
import json
import os
import platform
import resource
import sys
import time

import torch
import torch.nn.functional as F

# The network is the fixtures' (tests/fixtures/pose_resnet.py), so both measure the same one.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fixtures"))
from pose_resnet import PoseResNet  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", nargs=2, type=int, default=[64, 85], metavar=("H", "W"))
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--arch", choices=["resnet34", "resnet18"], default="resnet34")
    ap.add_argument("--steps", type=int, default=5, help="timed iterations (after 2 warm-ups)")
    ap.add_argument("--hidden", type=int, default=2048)
    ap.add_argument("--outputs", type=int, default=28)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--precision", choices=["fp32", "bf16"], default="fp32",
                    help="bf16: torch.autocast('cpu', bfloat16) with channels_last, PyTorch's fastest CPU mode")
    a = ap.parse_args()

    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    h, w = a.size
    model = PoseResNet(a.hidden, a.outputs, a.arch)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, weight_decay=5e-4)
    x = torch.randn(a.batch, 3, h, w)
    bf16 = a.precision == "bf16"
    if bf16:
        model = model.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)
    autocast = lambda: torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)
    target = torch.randn(a.batch, a.outputs)

    def train_step():
        opt.zero_grad(set_to_none=True)
        with autocast():
            out = model(x)
        loss = F.mse_loss(out.float(), target)
        loss.backward()
        opt.step()
        return loss.item()

    model.train()
    for _ in range(a.warmup):
        train_step()
    t0 = time.perf_counter()
    for _ in range(a.steps):
        train_step()
    train_s = (time.perf_counter() - t0) / a.steps

    model.eval()
    with torch.no_grad(), autocast():
        for _ in range(a.warmup):
            model(x)
        t0 = time.perf_counter()
        for _ in range(a.steps):
            model(x).sum().item()
        infer_s = (time.perf_counter() - t0) / a.steps

    # ru_maxrss is in KiB on Linux, bytes on macOS
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rss_mb = rss / (1024 * 1024) if platform.system() == "Darwin" else rss / 1024
    print(json.dumps({
        "train_img_s": round(a.batch / train_s, 2),
        "infer_img_s": round(a.batch / infer_s, 2),
        "train_step_s": round(train_s, 4),
        "infer_batch_s": round(infer_s, 4),
        "peak_rss_mb": round(rss_mb, 1),
        "torch": torch.__version__,
        "precision": a.precision,
        "arch": a.arch,
        "size": [h, w],
        "batch": a.batch,
        "threads": a.threads,
        "steps": a.steps,
        "hidden": a.hidden,
        "outputs": a.outputs,
        "cpu": platform.processor() or platform.machine(),
    }))


if __name__ == "__main__":
    main()
