"""The NetVLADLoupe head alone in PyTorch (train mode), the twin of
`cargo run --release -p viper-models --example netvlad_head`: forward, and forward + backward
of a fixed linear loss, medians over REPS.

    python tests/torch_netvlad_head.py [REPS] [BATCH] [THREADS]
"""
import sys
import time

import torch
import torch.nn.functional as F


def main():
    reps = int(sys.argv[1]) if len(sys.argv) > 1 else 200
    b = int(sys.argv[2]) if len(sys.argv) > 2 else 28
    torch.set_num_threads(int(sys.argv[3]) if len(sys.argv) > 3 else 2)
    n, c, k, d = 20, 64, 64, 256
    torch.manual_seed(0)
    w1 = (torch.randn(c, k) / c**0.5).requires_grad_()
    w2 = (torch.randn(1, c, k) / c**0.5).requires_grad_()
    w3 = (torch.randn(c * k, d) / c**0.5).requires_grad_()
    bn1, bn2 = torch.nn.BatchNorm1d(k), torch.nn.BatchNorm1d(d)
    x = torch.rand(b, n, c).mul(2).sub(1).requires_grad_()
    w = torch.rand(b, d).mul(2).sub(1)

    def head(x):
        x = F.normalize(x, dim=2)
        act = bn1(x.reshape(b * n, c) @ w1).reshape(b, n, k).softmax(-1)
        a = act.sum(1, keepdim=True) * w2
        vlad = (act.transpose(1, 2) @ x).transpose(1, 2) - a
        vlad = F.normalize(F.normalize(vlad, dim=1).reshape(b, c * k), dim=1)
        return bn2(vlad @ w3)

    fwd, total = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        loss = (head(x) * w).sum()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        fwd.append(t1 - t0)
        total.append(t2 - t0)
    fwd.sort()
    total.sort()
    print(
        f"NetVLAD head (PyTorch {torch.__version__}), {b}x{n}x{c}, K = {k}, d = {d}, {reps} "
        f"repetitions: forward {fwd[reps // 2] * 1e3:.3f} ms, forward + backward "
        f"{total[reps // 2] * 1e3:.3f} ms (medians)"
    )


if __name__ == "__main__":
    main()
