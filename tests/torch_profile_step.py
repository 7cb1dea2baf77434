#!/usr/bin/env python3
"""PyTorch side of `cargo xtask bench-train --profile P` (issue 7): a real training step of a profile.

Builds the profile's model (VGG-19 widths and input size read from
crates/viper-models/profiles/<P>.toml; GeM head = signed cube root of mean x^3 + MLP with
LeakyReLU 0.01; NetVLAD = PointNetVLAD's Loupe with BatchNorm), then times forward (train mode)
+ triplet loss on cosine similarity (4 anchors, 1 positive, 1 or 5 negatives, one random
positive and negative per anchor, margin 1) + backward + SGD with momentum 0.9, lr 0.002, for
batches of 12 and 28 images. Prints one line per (aggregator, batch) in the Rust format.
Optional: exits 0 with a message when torch is not installed. `load_profile`, `build_net` and
`descriptors` are shared with tests/torch_method_step.py (a method's full step).

Usage: python3 tests/torch_profile_step.py --profile cpu [--threads 2] [--steps 5] [--warmup 1]
       [--device cuda]   (the GPU side of `viper gpu-check`; each step ends with a synchronize)
"""
import argparse
import os
import statistics
import sys
import time
import tomllib
from pathlib import Path

PROFILES = Path(__file__).resolve().parent.parent / "crates" / "viper-models" / "profiles"
CONVS_PER_BLOCK = [2, 2, 4, 4, 4]


def load_profile(name):
    """The profile TOML as a dict; (None, message) when it cannot be used."""
    path = PROFILES / f"{name}.toml"
    try:
        prof = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        return None, f"{path}: {e}"
    if prof.get("backbone", "vgg19") != "vgg19":
        return None, f"{path}: only VGG-19 profiles are supported"
    return prof, None


def build_net(prof, aggregator):
    """The profile's model as viper-models builds it: {"features": VGG, "head": GeM or Loupe}."""
    import torch
    import torch.nn as nn
    import torch.nn.functional as F
    widths, d = prof["channels"], prof["descriptor_dim"]
    hidden, k = prof["mlp_hidden"], prof["netvlad_clusters"]

    def backbone():
        layers, c_in = [], 3
        for block, n in enumerate(CONVS_PER_BLOCK):
            for _ in range(n):
                conv = nn.Conv2d(c_in, widths[block], 3, padding=1)
                nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(conv.bias)
                layers += [conv, nn.ReLU(inplace=True)]
                c_in = widths[block]
            if block < 4:
                layers.append(nn.MaxPool2d(2))
        return nn.Sequential(*layers)

    class Gem(nn.Module):
        def __init__(self, c):
            super().__init__()
            self.mlp = nn.Sequential(nn.Linear(c, hidden), nn.LeakyReLU(0.01), nn.Linear(hidden, d))

        def forward(self, x):  # B x N x C
            m = x.pow(3).mean(1)
            return self.mlp(m.sign() * m.abs().clamp_min(1e-12).pow(1 / 3))

    class Loupe(nn.Module):
        def __init__(self, c):
            super().__init__()
            s = c ** -0.5
            self.cw = nn.Parameter(torch.randn(c, k) * s)
            self.cw2 = nn.Parameter(torch.randn(1, c, k) * s)
            self.hw = nn.Parameter(torch.randn(c * k, d) * s)
            self.bn1, self.bn2 = nn.BatchNorm1d(k), nn.BatchNorm1d(d)

        def forward(self, x):
            b, n, c = x.shape
            act = F.softmax(self.bn1((x.reshape(b * n, c) @ self.cw)).reshape(b, n, k), -1)
            a = act.sum(1, keepdim=True) * self.cw2
            vlad = (act.transpose(1, 2) @ x).transpose(1, 2) - a
            vlad = F.normalize(F.normalize(vlad, dim=1).reshape(b, c * k), dim=1)
            return self.bn2(vlad @ self.hw)

    head = {"gem": Gem, "netvlad": Loupe}[aggregator]
    return nn.ModuleDict({"features": backbone(), "head": head(widths[4])})


def descriptors(net, x):
    """Raw (not normalised) descriptors B x d of images x: backbone, then the head over positions."""
    return net["head"](net["features"](x).flatten(2).transpose(1, 2))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="cpu")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    a = p.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
    try:
        import torch
        import torch.nn.functional as F
    except ImportError:
        print("torch_profile_step: skipped: PyTorch is not installed (pip install torch)")
        return 0
    prof, problem = load_profile(a.profile)
    if problem:
        print(f"torch_profile_step: error: {problem}", file=sys.stderr)
        return 2
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    dev = torch.device(a.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        print(f"torch_profile_step: error: --device {a.device}: torch sees no GPU", file=sys.stderr)
        return 2
    if dev.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = False  # f32 like candle's cuBLAS calls
        torch.backends.cudnn.allow_tf32 = False

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
    h, w = prof["input_height"], prof["input_width"]

    where = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"{torch.get_num_threads()} threads"
    print(f"torch {torch.__version__} --profile {a.profile}: input 3x{h}x{w}, {where}, "
          f"median of {a.steps} steps after {a.warmup} warm-up")
    gen = torch.Generator().manual_seed(0)
    for name in ["gem", "netvlad"]:
        for batch, negatives in [(12, 1), (28, 5)]:
            net = build_net(prof, name).to(dev)
            net.train()
            opt = torch.optim.SGD(net.parameters(), lr=0.002, momentum=0.9)
            x = torch.rand(batch, 3, h, w).to(dev)
            times = []
            for i in range(a.warmup + a.steps):
                sync()
                t0 = time.perf_counter()
                opt.zero_grad(set_to_none=True)
                g = F.normalize(descriptors(net, x), dim=1, eps=1e-8)
                anc, pos, neg = g[:4], g[4:8], g[8:].reshape(4, negatives, -1)
                j = torch.randint(negatives, (4,), generator=gen).to(dev)
                s_ap = (anc * pos).sum(1)
                s_an = (anc * neg[torch.arange(4, device=dev), j]).sum(1)
                loss = F.relu(s_an - s_ap + 1.0).mean()
                loss.backward()
                opt.step()
                sync()
                if i >= a.warmup:
                    times.append(time.perf_counter() - t0)
            s = statistics.median(times)
            print(f"  {name:<8} batch {batch:>2}: median step {s:.4f} s, {batch / s:.1f} images/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
