#!/usr/bin/env python3
"""PyTorch counterpart of `lieposenet bench --epoch`: one real training epoch over the training
split of a 7-Scenes- or Cambridge-layout folder (PNG / JPEG decode, Resize(256), ToTensor, Normalize in a DataLoader,
then forward + loss + backward + Adam), ResNet34 + 2048 hidden + 28 outputs, no evaluation.
Prints one JSON line.

    .venv-torch/bin/python benches/torch_epoch.py --data runs/synth-epoch --batch 16 --threads 2
"""
import argparse
import json
import os
import platform
import resource
import time

import torch
import torch.nn.functional as F
import torchvision.transforms as T
from PIL import Image

from torch_step import PoseResNet


def is_scene(d):
    return any(os.path.isfile(os.path.join(d, f)) for f in ("TrainSplit.txt", "dataset_train.txt"))


class Scenes(torch.utils.data.Dataset):
    """The training split of 7-Scenes-layout scenes (PNG or JPEG frames) or Cambridge-layout
    ones (dataset_train.txt), as the reference code reads them."""

    def __init__(self, root, size):
        scenes = [root] if is_scene(root) else sorted(
            os.path.join(root, d) for d in os.listdir(root) if is_scene(os.path.join(root, d)))
        self.frames = []  # (image path, camera centre)
        for s in scenes:
            if os.path.isfile(os.path.join(s, "dataset_train.txt")):
                for line in list(open(os.path.join(s, "dataset_train.txt")))[3:]:
                    f = line.split()
                    if len(f) == 8:
                        self.frames.append((os.path.join(s, f[0]), [float(v) for v in f[1:4]]))
                continue
            for line in open(os.path.join(s, "TrainSplit.txt")):
                line = line.strip()
                if not line:
                    continue
                seq = os.path.join(s, "seq-%02d" % int(line.lower().replace("sequence", "")))
                for f in sorted(os.listdir(seq)):
                    if f.endswith((".color.png", ".color.jpg")):
                        pose = os.path.join(seq, f.rsplit(".color.", 1)[0] + ".pose.txt")
                        m = [[float(v) for v in l.split()] for l in open(pose) if l.strip()]
                        self.frames.append((os.path.join(seq, f), [m[0][3], m[1][3], m[2][3]]))
        self.tf = T.Compose([T.Resize(size), T.ToTensor(),
                             T.Normalize([0.485, 0.456, 0.406], [0.229, 0.224, 0.225])])

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        p, t = self.frames[i]
        return self.tf(Image.open(p).convert("RGB")), torch.tensor(t)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workers", type=int, default=1, help="DataLoader worker processes")
    ap.add_argument("--resize", type=int, default=256)
    ap.add_argument("--max-steps", type=int, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    ds = Scenes(a.data, a.resize)
    dl = torch.utils.data.DataLoader(ds, batch_size=a.batch, shuffle=True, num_workers=a.workers)
    model = PoseResNet(2048, 28, "resnet34")
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, weight_decay=5e-4)
    model.train()
    images = 0
    t0 = time.perf_counter()
    for step, (x, t) in enumerate(dl):
        if a.max_steps is not None and step >= a.max_steps:
            break
        opt.zero_grad(set_to_none=True)
        out = model(x)
        loss = F.mse_loss(out[:, :3], t)
        loss.backward()
        opt.step()
        images += x.shape[0]
    secs = time.perf_counter() - t0
    img_s = images / secs
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"engine": "pytorch", "torch": torch.__version__, "frames": len(ds),
                      "timed_images": images, "batch": a.batch, "resize": a.resize,
                      "threads": a.threads, "workers": a.workers, "seconds": round(secs, 2),
                      "img_s": round(img_s, 3), "epoch_minutes": round(len(ds) / img_s / 60, 2),
                      "extrapolated": images < len(ds), "peak_rss_mb": round(rss, 1),
                      "cpu": platform.machine()}))


if __name__ == "__main__":
    main()
