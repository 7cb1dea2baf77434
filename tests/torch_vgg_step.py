#!/usr/bin/env python3
"""PyTorch side of `cargo xtask bench-train` (issue 7): the same VGG-19 training step.

VGG-19 conv1_1..conv5_4 + ReLU (16 convs, 4 max-pools, no pool5), batch 8, 3x120x160, every
layer trainable, loss = mean of the squared feature map, forward + backward + plain SGD step,
2 threads. Prints `median step: <s> s` like the Rust benchmark, so the two can be compared side
by side on the same machine. Optional: exits 0 with a message when torch is not installed.

Usage: python3 tests/torch_vgg_step.py [--batch 8] [--height 120] [--width 160]
                                         [--threads 2] [--steps 5] [--warmup 1]
"""
import argparse
import os
import statistics
import sys
import time

VGG19_TO_CONV5_4 = [64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M",
                    512, 512, 512, 512, "M", 512, 512, 512, 512]


def forward_flops(batch, h, w):
    """Forward FLOPs of the convolutions, 2 per multiply-add (same count as the Rust bench)."""
    c_in, flops = 3, 0
    for v in VGG19_TO_CONV5_4:
        if v == "M":
            h, w = h // 2, w // 2
        else:
            flops += 2 * batch * v * h * w * c_in * 9
            c_in = v
    return flops


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    a = p.parse_args()

    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
    try:
        import torch
        import torch.nn as nn
    except ImportError:
        print("torch_vgg_step: skipped: PyTorch is not installed (pip install torch)")
        return 0

    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    layers, c_in = [], 3
    for v in VGG19_TO_CONV5_4:
        if v == "M":
            layers.append(nn.MaxPool2d(2))
        else:
            conv = nn.Conv2d(c_in, v, 3, padding=1)
            nn.init.kaiming_normal_(conv.weight, nonlinearity="relu")
            nn.init.zeros_(conv.bias)
            layers += [conv, nn.ReLU(inplace=True)]
            c_in = v
    net = nn.Sequential(*layers)
    opt = torch.optim.SGD(net.parameters(), lr=1e-3)
    x = torch.rand(a.batch, 3, a.height, a.width)
    flops = forward_flops(a.batch, a.height, a.width)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {a.batch} x 3x{a.height}x{a.width}, "
          f"{a.steps} steps after {a.warmup} warm-up")

    fwd, step, cpu = [], [], []
    for i in range(a.warmup + a.steps):
        c0 = time.process_time()
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss = net(x).square().mean()
        t1 = time.perf_counter()
        loss.backward()
        opt.step()
        t2 = time.perf_counter()
        c = time.process_time() - c0
        tag = "warm-up" if i < a.warmup else "step"
        print(f"  {tag} {i}: forward {t1 - t0:.3f} s, total {t2 - t0:.3f} s, cpu {c:.2} s (loss {loss.item():.4e})")
        if i >= a.warmup:
            cpu.append(c)
            fwd.append(t1 - t0)
            step.append(t2 - t0)
    f, s = statistics.median(fwd), statistics.median(step)
    print(f"median forward: {f:.3f} s")
    print(f"median step: {s:.3f} s")
    print(f"images/s: {a.batch / s:.2f}")
    c = statistics.median(cpu)
    print(f"median cpu time per step: {c:.2f} s ({c / a.threads:.2f} s per thread; on a busy machine compare this)")
    print(f"GFLOP/s: {3 * flops / s / 1e9:.1f} (step, 3x forward convs), forward alone {flops / f / 1e9:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
