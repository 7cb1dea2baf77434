"""R@100P on an N×N matrix: viper_rs from Python against the `viper metrics r100p` CLI.

Usage (after `pip install ./python` and `cargo build --release -p viper-runner`):

    python python/benchmarks/r100p_vs_cli.py [--n 12000] [--viper target/release/viper]

Writes S.npy (cosine similarities of a sequence of descriptors, float32) and G.npy (Nordland's
ground truth 1/(|i-j|+1), float32) under target/bench-r100p/, then times, best of --repeat:

- cli:        `viper metrics r100p --similarity S.npy --relevance G.npy --threshold 1/3.5`
- python:     a fresh interpreter that imports numpy and viper_rs, np.load()s both files and
              calls r100p_per_query(S, G, threshold=1/3.5): the same work as the CLI
- in-process: r100p_per_query on arrays already in memory (threshold pass, finiteness check
              and metric only)

Every path must give the same value.
"""

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

THRESHOLD = 1 / 3.5


def best_of(repeat, fn):
    times, value = [], None
    for _ in range(repeat):
        start = time.perf_counter()
        value = fn()
        times.append(time.perf_counter() - start)
    return min(times), value


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=12000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--viper", default="target/release/viper")
    parser.add_argument("--out", default="target/bench-r100p")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    sim_path = os.path.join(args.out, f"S{args.n}.npy")
    gt_path = os.path.join(args.out, f"G{args.n}.npy")
    if not (os.path.exists(sim_path) and os.path.exists(gt_path)):
        # descriptors of a sequence: an AR(1) walk, so neighbouring frames look alike
        rng = np.random.default_rng(0)
        noise = rng.normal(size=(args.n, 64)).astype(np.float32)
        x = np.empty_like(noise)
        x[0] = noise[0]
        for t in range(1, args.n):
            x[t] = 0.9 * x[t - 1] + 0.45 * noise[t]
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        np.save(sim_path, x @ x.T)
        i = np.arange(args.n, dtype=np.float32)
        np.save(gt_path, 1.0 / (np.abs(i[:, None] - i[None, :]) + 1.0))

    cli = [args.viper, "metrics", "r100p", "--similarity", sim_path, "--relevance", gt_path,
           "--threshold", repr(THRESHOLD)]
    t_cli, out = best_of(args.repeat, lambda: subprocess.run(
        cli, check=True, capture_output=True, text=True).stdout)
    r_cli = json.loads(out)["r100p"]

    script = (
        "import numpy as np, viper_rs\n"
        f"S = np.load({sim_path!r}); G = np.load({gt_path!r})\n"
        f"print(repr(viper_rs.r100p_per_query(S, G, threshold={THRESHOLD!r})))\n"
    )
    t_py, out = best_of(args.repeat, lambda: subprocess.run(
        [sys.executable, "-c", script], check=True, capture_output=True, text=True).stdout)
    r_py = float(out)

    import viper_rs

    sim, gt = np.load(sim_path), np.load(gt_path)
    t_in, r_in = best_of(args.repeat, lambda: viper_rs.r100p_per_query(sim, gt, threshold=THRESHOLD))
    t_mask, r_mask = best_of(args.repeat, lambda: viper_rs.r100p_per_query(sim, gt > THRESHOLD))

    assert r_cli == r_py == r_in == r_mask, (r_cli, r_py, r_in, r_mask)
    print(f"n = {args.n}, R@100P = {r_cli}, RAYON_NUM_THREADS = {os.environ.get('RAYON_NUM_THREADS', 'all cores')}")
    print(f"cli (process, load + compute):    {t_cli:.3f} s   {' '.join(cli)}")
    print(f"python (process, load + compute): {t_py:.3f} s   ratio {t_py / t_cli:.2f}")
    print(f"python in-process, float G:       {t_in:.3f} s")
    print(f"python in-process, bool mask:     {t_mask:.3f} s")


if __name__ == "__main__":
    main()
