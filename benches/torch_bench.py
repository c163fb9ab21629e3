"""What the PyTorch convolution benches share (torch_conv.py, torch_layers.py): the timer and
one geometry's forward, backward-data and backward-weight calls."""
import time

import torch


def median_secs(f, reps=3, secs=0.0):
    """Median seconds per call of `f` after one warm-up, over at least max(reps, 3) calls and
    at least `secs` seconds."""
    f()
    v = []
    start = time.perf_counter()
    while len(v) < max(reps, 3) or time.perf_counter() - start < secs:
        t = time.perf_counter()
        f()
        v.append(time.perf_counter() - t)
    v.sort()
    return v[len(v) // 2]


def conv_calls(n, ci, h, w, co, k, s, p, bf16=False):
    """Random operands in [-0.5, 0.5) for a k x k conv2d of stride s and padding p, and its
    output, with the forward, backward-data and backward-weight calls on them
    (aten.convolution_backward with one output mask at a time, the calls autograd makes).
    With bf16 the operands are bf16 and channels_last, as autocast hands them to the
    convolution. Call it under torch.no_grad()."""
    x = torch.rand(n, ci, h, w) - 0.5
    wt = torch.rand(co, ci, k, k) - 0.5
    if bf16:
        x = x.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
        wt = wt.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    y = torch.nn.functional.conv2d(x, wt, None, s, p)
    dy = torch.rand_like(y) - 0.5

    def bwd(mask):
        return torch.ops.aten.convolution_backward(
            dy, x, wt, None, [s, s], [p, p], [1, 1], False, [0, 0], 1, mask
        )

    calls = (
        lambda: torch.nn.functional.conv2d(x, wt, None, s, p),
        lambda: bwd([True, False, False]),
        lambda: bwd([False, True, False]),
    )
    return y, calls
