"""Frames for benches/jpeg_vs_pil.sh, and Pillow + torchvision's time on them.

  jpeg_pil.py make OUT_DIR RENDERED_PNG   # writes the six JPEG frames (PIL quality 90, 4:2:0)
  jpeg_pil.py time REPS FRAME.jpg...      # per frame, one JSON line: median ms of
                                          # Image.open(p).convert('RGB') + Resize(256)
"""
import json
import os
import sys
import time

import numpy as np
import torch
import torchvision
from PIL import Image
from torchvision import transforms


def noise(h, w, alpha, seed):
    """Colour noise with a 1/f^alpha amplitude spectrum, mean 120, std 50, clipped."""
    rng = np.random.default_rng(seed)
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1
    chans = []
    for _ in range(3):
        spec = (rng.standard_normal(f.shape) + 1j * rng.standard_normal(f.shape)) / f**alpha
        chans.append(np.fft.irfft2(spec, s=(h, w)))
    x = np.stack(chans, -1)
    x = (x - x.mean()) / x.std() * 50 + 120
    return Image.fromarray(np.clip(x, 0, 255).astype(np.uint8))


def make(out, rendered_png):
    os.makedirs(out, exist_ok=True)
    src = Image.open(rendered_png).convert("RGB")
    for w, h in [(1920, 1080), (1024, 576)]:
        im = src if src.size == (w, h) else src.resize((w, h), Image.BILINEAR)
        im.save(os.path.join(out, f"rendered_{w}x{h}.jpg"), quality=90)
        noise(h, w, 1.5, 1).save(os.path.join(out, f"noise-f1.5_{w}x{h}.jpg"), quality=90)
        noise(h, w, 1.0, 2).save(os.path.join(out, f"noise-f1_{w}x{h}.jpg"), quality=90)


def time_frames(reps, frames):
    torch.set_num_threads(1)
    resize = transforms.Resize(256)
    for p in frames:
        def once():
            return resize(Image.open(p).convert("RGB"))
        once()
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            out = once()
            ts.append((time.perf_counter() - t0) * 1e3)
        ts.sort()
        print(json.dumps({
            "frame": p, "out": list(out.size), "pil_ms": ts[len(ts) // 2],
            "pillow": Image.__version__, "torchvision": torchvision.__version__,
        }))


if __name__ == "__main__":
    if sys.argv[1] == "make":
        make(sys.argv[2], sys.argv[3])
    else:
        time_frames(int(sys.argv[2]), sys.argv[3:])
