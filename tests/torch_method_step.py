#!/usr/bin/env python3
"""PyTorch side of `cargo xtask bench-train --profile P --method M` (issue 13): a method's step.

Times, with torch's own autograd, what `viper_runner::bench` times of the trainer:
* the optimizer step of environment 2 (teacher = copy of the model after one step of
  environment 1, the anchoring penalty active): forward (train mode) of the tuple's images laid
  out [anchors | positives | negatives], teacher forward (no_grad, the method's teacher mode),
  triplet loss on cosine similarity with the method's miner (choices made on the host, like
  ours), each regularizer term (RMAS: importance |d||C||_F/dθ| by autograd.grad, running mean
  over images, penalty Σ Ω̄ (θ−θ*)² with Ω̄ capped by the curvature limit; PKD: KL of the
  row-softmaxed Gram matrices, diagonal zeroed, official or paper scale; RKD: SmoothL1 between
  cosine matrices), backward, SGD (torch.optim.SGD, the method's lr and momentum), miner observe;
* one evaluation: N random frames described in eval mode in batches of 8 (no_grad), L2
  normalisation, cosine similarity, mean off-diagonal cosine, R@100P per query and recall@1/5/10/20
  against the relevance 0 < |i − j| ≤ 2.
The model is torch_profile_step.py's (the profile's widths, GeM or NetVLAD Loupe). Exits 0 with
a message when torch is not installed.

Usage: python3 tests/torch_method_step.py --profile quick --method viper [--aggregator gem]
       [--threads 2] [--steps 5] [--warmup 1] [--eval-frames 300] [--eval-repeats 3] [--json]
--method: a name in configs/methods/, a .toml or .json file, or the method as inline JSON (what
xtask passes: the config the Rust side resolved, every default filled in).
"""
import argparse
import copy
import json
import math
import os
import statistics
import sys
import time
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from torch_profile_step import build_net, descriptors, load_profile  # noqa: E402

METHODS = Path(__file__).resolve().parent.parent / "configs" / "methods"
EVAL_BATCH = 8  # the dataset specs' batch_size
RELEVANT_OFFSET = 2
RECALL_KS = [1, 5, 10, 20]
# The defaults of crates/viper-regularizers/src/config.rs and viper-runner's method.rs.
TERM_DEFAULTS = {
    "rmas": {"weight": 100.0, "importance": "abs", "eps": 1e-8},
    "pkd": {"weight": 2.0, "scale": "official", "official_t": 0.01},
    "rkd": {"weight": 2.0, "eps": 1e-8, "beta": 1.0},
}
ALIASES = {"rmas_importance": "importance", "pkd_scale": "scale"}
TRAINING_DEFAULTS = {"carry_state_across_environments": False, "teacher_mode": "eval",
                     "penalty_curvature_limit": 0.5}
OPTIMIZER_DEFAULTS = {"momentum": 0.0, "dampening": 0.0, "weight_decay": 0.0, "nesterov": False,
                      "max_grad_norm": None}
MINERS = ("random", "hard", "adaptive", "smart")


class Problem(Exception):
    """A bad argument or config: printed as one error line, exit 2."""


def load_method(spec):
    """The method config as a dict with every default this script relies on filled in."""
    try:
        if spec.lstrip().startswith("{"):
            m = json.loads(spec)
        else:
            path = Path(spec) if spec.endswith((".toml", ".json")) else METHODS / f"{spec}.toml"
            text = path.read_text()
            m = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (OSError, ValueError) as e:  # JSONDecodeError and TOMLDecodeError are ValueErrors
        raise Problem(f"--method {spec[:80]}: {e}") from e
    try:
        m["triplet"].setdefault("margin", 1.0)
        m["optimizer"] = {**OPTIMIZER_DEFAULTS, **m["optimizer"]}
        m["training"] = {**TRAINING_DEFAULTS, **m.get("training", {})}
        kind = m["miner"]["kind"]
        terms = []
        for t in m.get("regularizers", []):
            t = {ALIASES.get(k, k): v for k, v in t.items()}
            if t["kind"] not in TERM_DEFAULTS:
                raise Problem(f"method {m['name']}: term {t['kind']!r} is not ported to PyTorch "
                              f"(supported: {', '.join(TERM_DEFAULTS)})")
            terms.append({**TERM_DEFAULTS[t["kind"]], **t})
        m["regularizers"] = terms
    except KeyError as e:
        raise Problem(f"method {spec[:80]}: missing field {e}") from e
    if kind not in MINERS:
        raise Problem(f"method {m['name']}: miner {kind!r} is not ported (supported: {', '.join(MINERS)})")
    return m


def max_stable_curvature(o):
    """SgdConfig::max_stable_curvature."""
    mu, d, lr = o["momentum"], o["dampening"], o["lr"]
    if o["nesterov"]:
        return 2 * (1 + mu) / (lr * (1 + 2 * mu))
    return 2 / lr if mu == 0 else 2 * (1 + mu) / (lr * (1 - d))


def make_miner(torch, cfg, seed):
    """viper-mining's miners: select(s_ap, s_an) on host lists → (positive, negative) indices."""
    kind = cfg["kind"]

    def at_rank(row, rank, hardest_first):
        order = sorted(range(len(row)), key=lambda i: -row[i] if hardest_first else row[i])
        return order[min(rank, len(row) - 1)]

    class Miner:
        def __init__(self):
            self.gen = torch.Generator().manual_seed(seed)
            self.pos_rank = self.neg_rank = 0
            self.previous = None
            self.hardness = 0.0
            self.shape = (1, 1)

        def select(self, s_ap, s_an):
            a, m, n = len(s_ap), len(s_ap[0]), len(s_an[0])
            self.shape = (m, n)
            if kind == "random":
                r = torch.randint(0, 1 << 30, (2 * a,), generator=self.gen).tolist()
                return [r[2 * i] % m for i in range(a)], [r[2 * i + 1] % n for i in range(a)]
            if kind == "smart":
                self.hardness = min(self.hardness, n - 1)
                pr, nr = 0, int(math.floor(self.hardness + 0.5))
            else:  # hard: ranks stay 0
                self.pos_rank, self.neg_rank = min(self.pos_rank, m - 1), min(self.neg_rank, n - 1)
                pr, nr = self.pos_rank, self.neg_rank
            return ([at_rank(r, pr, False) for r in s_ap], [at_rank(r, nr, True) for r in s_an])

        def observe(self, losses):
            if not losses or not all(math.isfinite(x) for x in losses):
                return
            loss = sum(losses) / len(losses)
            if kind == "adaptive":
                if self.previous is not None:
                    delta = loss - self.previous
                    if delta > cfg["easier_threshold"]:
                        self.pos_rank, self.neg_rank = self.pos_rank + 1, self.neg_rank + 1
                    elif -delta > cfg["harder_threshold"]:
                        self.pos_rank, self.neg_rank = max(self.pos_rank - 1, 0), max(self.neg_rank - 1, 0)
                    m, n = self.shape
                    self.pos_rank, self.neg_rank = min(self.pos_rank, m - 1), min(self.neg_rank, n - 1)
                self.previous = loss
            elif kind == "smart":
                active = sum(1 for x in losses if x > 0.0) / len(losses)
                self.hardness = min(max(self.hardness + 2.0 * (active - cfg["target_active"]), 0.0),
                                    self.shape[1] - 1)
    return Miner()


def make_terms(torch, F, method):
    """The method's regularizer terms with viper-regularizers' lifecycle (begin, loss, end)."""

    def cosine_matrix(g, eps):
        sq = g.pow(2).sum(1, keepdim=True)
        return (g @ g.t()) / (sq @ sq.t()).clamp_min(eps * eps).sqrt()

    class Anchor:  # anchor.rs: Σ Ω̄_old (θ − θ*)², Ω̄_old = mean of the finished Ω, capped
        def __init__(self):
            self.finished, self.cap, self.old_sum, self.old_mean = 0, None, None, None

        def begin(self, params):
            self.star = [p.detach().clone() for p in params]
            self.current = [torch.zeros_like(p) for p in params]
            self.seen = 0.0

        def accumulate(self, imp, count):
            total = self.seen + count
            self.current = [((c * self.seen + i) / total if i is not None else c * self.seen / total)
                            for c, i in zip(self.current, imp)]
            self.seen = total

        def end(self):
            self.old_sum = self.current if self.finished == 0 else [
                s + c for s, c in zip(self.old_sum, self.current)]
            self.finished += 1
            self.refresh()

        def refresh(self):
            if self.finished:
                self.old_mean = [s / self.finished for s in self.old_sum]
                if self.cap is not None:
                    self.old_mean = [m.clamp_max(self.cap) for m in self.old_mean]

        def penalty(self, params):
            if self.finished == 0:
                return None
            total = None
            for p, s, o in zip(params, self.star, self.old_mean):
                term = ((p - s).pow(2) * o).sum()
                total = term if total is None else total + term
            return total

    class Term:
        def __init__(self, cfg):
            self.cfg, self.name, self.weight = cfg, cfg["kind"], cfg["weight"]
            self.anchor = Anchor() if self.name == "rmas" else None
            self.teacher_ready = False

        def needs_teacher(self):
            return self.name != "rmas" and self.teacher_ready

        def limit_curvature(self, max_curvature):
            if self.anchor:
                self.anchor.cap = max_curvature / 2

        def begin(self, params):
            if self.anchor:
                self.anchor.begin(params)

        def end(self):
            if self.anchor:
                self.anchor.end()
            self.teacher_ready = True

        def loss(self, student, teacher, params):
            c = self.cfg
            if self.name == "rmas":  # mas.rs: a separate backward of ‖C‖_F, not added to the loss
                c_f = cosine_matrix(student, c["eps"]).pow(2).sum().clamp_min(1e-30).sqrt()
                grads = torch.autograd.grad(c_f, params, retain_graph=True, allow_unused=True)
                imp = [None if g is None else (g.abs() if c["importance"] == "abs" else g.pow(2))
                       for g in grads]
                self.anchor.accumulate(imp, student.shape[0])
                return self.anchor.penalty(params)
            if not self.teacher_ready:
                return None
            b, d = student.shape
            if self.name == "pkd":  # distill.rs
                s = 1 / math.sqrt(d) if c["scale"] == "paper" else c["official_t"] / round(math.sqrt(d))
                mask = 1 - torch.eye(b, dtype=student.dtype)
                h_s, h_t = (student @ student.t()) * mask * s, (teacher @ teacher.t()) * mask * s
                log_q = F.log_softmax(h_t, -1)
                return (log_q.exp() * (log_q - F.log_softmax(h_s, -1))).sum() / b
            return F.smooth_l1_loss(cosine_matrix(student, c["eps"]), cosine_matrix(teacher, c["eps"]),
                                    beta=c["beta"])

    terms = [Term(t) for t in method["regularizers"]]
    kappa = method["training"]["penalty_curvature_limit"]
    if kappa > 0:
        bound = kappa * max_stable_curvature(method["optimizer"])
        for t in terms:
            if t.weight > 0:
                t.limit_curvature(bound / t.weight)
    return terms


class MethodStep:
    """The trainer's state at the start of environment 2, and its optimizer step."""

    def __init__(self, torch, F, prof, aggregator, method, seed):
        self.torch, self.F, self.method = torch, F, method
        torch.manual_seed(seed)
        self.net = build_net(prof, aggregator)
        self.net.train()
        self.params = list(self.net.parameters())
        tri = method["triplet"]
        self.a, self.m, self.n = tri["anchors"], tri["positives"], tri["negatives"]
        self.images = self.a * (1 + self.m + self.n)
        self.x = torch.rand(self.images, 3, prof["input_height"], prof["input_width"])
        self.seed = seed
        self.opt = self.new_optimizer()
        self.miner = make_miner(torch, method["miner"], seed)
        self.terms = make_terms(torch, F, method)
        self.teacher = None
        for t in self.terms:
            t.begin(self.params)
        self.step()  # environment 1: RMAS gathers an importance
        for t in self.terms:
            t.end()
        self.teacher = copy.deepcopy(self.net).requires_grad_(False)
        self.teacher.train(method["training"]["teacher_mode"] == "train")
        for t in self.terms:
            t.begin(self.params)
        if not method["training"]["carry_state_across_environments"]:
            self.miner = make_miner(torch, method["miner"], seed)
            self.opt = self.new_optimizer()

    def new_optimizer(self):
        o = self.method["optimizer"]
        return self.torch.optim.SGD(self.params, lr=o["lr"], momentum=o["momentum"],
                                    dampening=o["dampening"], weight_decay=o["weight_decay"],
                                    nesterov=o["nesterov"])

    def step(self):
        torch, F, a, m, n = self.torch, self.F, self.a, self.m, self.n
        t0 = time.perf_counter()
        self.opt.zero_grad(set_to_none=True)
        desc = descriptors(self.net, self.x)
        teacher = None
        if self.teacher is not None and any(t.needs_teacher() for t in self.terms):
            with torch.no_grad():
                teacher = descriptors(self.teacher, self.x)
        if not math.isfinite(desc.sum().item()):
            raise Problem("non-finite descriptors (the model diverged)")
        t1 = time.perf_counter()
        g = F.normalize(desc, dim=1, eps=1e-8)
        d = g.shape[1]
        anc = g[:a].reshape(a, 1, d)
        s_ap = (anc * g[a:a + a * m].reshape(a, m, d)).sum(-1)
        s_an = (anc * g[a + a * m:].reshape(a, n, d)).sum(-1)
        pos, neg = self.miner.select(s_ap.detach().tolist(), s_an.detach().tolist())
        chosen_ap = s_ap.gather(1, torch.tensor(pos).reshape(a, 1)).squeeze(1)
        chosen_an = s_an.gather(1, torch.tensor(neg).reshape(a, 1)).squeeze(1)
        per_anchor = F.relu(chosen_an - chosen_ap + self.method["triplet"]["margin"])
        per_anchor_values = per_anchor.detach().tolist()
        triplet = per_anchor.mean()
        active = [(t, v) for t in self.terms
                  if (v := t.loss(desc, teacher, self.params)) is not None]
        total = triplet
        for t, v in active:
            total = total + v * t.weight
        value = total.item()
        if not math.isfinite(value):
            raise Problem(f"non-finite loss {value}")
        t2 = time.perf_counter()
        total.backward()
        t3 = time.perf_counter()
        grad_norm = math.sqrt(sum(p.grad.pow(2).sum().item() for p in self.params if p.grad is not None))
        clip = self.method["optimizer"]["max_grad_norm"]
        if clip is not None:
            torch.nn.utils.clip_grad_norm_(self.params, clip)
        self.opt.step()
        self.miner.observe(per_anchor_values)
        losses = {"triplet": triplet.item(), **{t.name: t.weight * v.item() for t, v in active}}
        t4 = time.perf_counter()
        phases = {"forward": t1 - t0, "losses": t2 - t1, "backward": t3 - t2, "update": t4 - t3}
        return {"losses": losses, "total": value, "grad_norm": grad_norm, "phases": phases}


def retrieval_scores(torch, sim, relevant):
    """R@100P per query (AirLoop's, viper-metrics' tie rule), recall@k and the mean cosine."""
    n = sim.shape[0]
    eye = torch.eye(n, dtype=torch.bool)
    rel, irr = relevant & ~eye, ~relevant & ~eye
    neg_inf = torch.tensor(float("-inf"))
    t = torch.where(irr, sim, neg_inf).amax(1).clamp_min(0.0)  # the self entry counts as 0
    count = rel.sum(1)
    leading = (rel & (sim > t[:, None])).sum(1)
    r100p = torch.where(count > 0, leading / count.clamp_min(1), 0.0).double().mean().item()
    best = torch.where(rel, sim, neg_inf).amax(1)
    ahead = (irr & (sim >= best[:, None])).sum(1)
    has = count > 0
    queries = int(has.sum())
    recall = [int(((ahead < k) & has).sum()) / queries if queries else 0.0 for k in RECALL_KS]
    mean_cosine = ((sim.double().sum() - sim.diagonal().double().sum()) / (n * (n - 1))).item()
    return r100p, recall, mean_cosine


def time_evaluation(torch, F, prof, aggregator, frames, repeats, warmup, seed):
    torch.manual_seed(seed)
    net = build_net(prof, aggregator).eval()
    x = torch.rand(frames, 3, prof["input_height"], prof["input_width"])
    batches = list(x.split(EVAL_BATCH))
    idx = torch.arange(frames)
    relevant = (idx[:, None] - idx[None, :]).abs() <= RELEVANT_OFFSET
    times, describe, score = [], [], []
    for k in range(warmup + repeats):
        t0 = time.perf_counter()
        with torch.no_grad():
            g = F.normalize(torch.cat([descriptors(net, b) for b in batches]), dim=1, eps=1e-8)
            t1 = time.perf_counter()
            sim = g @ g.t()
        if not bool(torch.isfinite(sim).all()):
            raise Problem("non-finite descriptor similarity")
        r100p, _, _ = retrieval_scores(torch, sim, relevant)
        t2 = time.perf_counter()
        if k >= warmup:
            times.append(t2 - t0)
            describe.append(t1 - t0)
            score.append(t2 - t1)
    return {"kind": "eval", "aggregator": aggregator, "frames": frames,
            "seconds": statistics.median(times), "describe": statistics.median(describe),
            "score": statistics.median(score), "r100p": r100p}


def time_step(torch, F, prof, aggregator, method, steps, warmup, seed):
    bench = MethodStep(torch, F, prof, aggregator, method, seed)
    times, phases, last = [], {k: [] for k in ("forward", "losses", "backward", "update")}, None
    for k in range(warmup + steps):
        last = bench.step()
        if k >= warmup:
            times.append(sum(last["phases"].values()))
            for name, v in last["phases"].items():
                phases[name].append(v)
    terms = ["triplet"] + sorted(k for k in last["losses"] if k != "triplet")
    return {"kind": "step", "aggregator": aggregator, "images": bench.images, "terms": terms,
            "loss": last["total"], "seconds": statistics.median(times),
            "phases": {k: statistics.median(v) for k, v in phases.items()}}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="cpu")
    p.add_argument("--method", default="viper")
    p.add_argument("--aggregator", choices=["gem", "netvlad", "both"], default="both")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--eval-frames", type=int, default=300)
    p.add_argument("--eval-repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="one JSON object on stdout (for xtask)")
    a = p.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
    try:
        import torch
        import torch.nn.functional as F
    except ImportError as e:
        why = f"PyTorch is not importable by {sys.executable} ({e}; pip install torch)"
        print(json.dumps({"skipped": why}) if a.json else f"torch_method_step: skipped: {why}")
        return 0
    try:
        if min(a.threads, a.steps, a.eval_repeats) < 1 or a.warmup < 0 or a.eval_frames < 2:
            raise Problem("--threads, --steps, --eval-repeats must be ≥ 1, --warmup ≥ 0, --eval-frames ≥ 2")
        prof, problem = load_profile(a.profile)
        if problem:
            raise Problem(problem)
        method = load_method(a.method)
        torch.set_num_threads(a.threads)
        aggregators = ["gem", "netvlad"] if a.aggregator == "both" else [a.aggregator]
        rows = []
        for agg in aggregators:
            rows.append(time_step(torch, F, prof, agg, method, a.steps, a.warmup, a.seed))
            rows.append(time_evaluation(torch, F, prof, agg, a.eval_frames, a.eval_repeats,
                                        a.warmup, a.seed))
    except Problem as e:
        print(f"torch_method_step: error: {e}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps({"torch": torch.__version__, "threads": torch.get_num_threads(), "rows": rows}))
        return 0
    print(f"torch {torch.__version__} --profile {a.profile} --method {method['name']}: "
          f"{torch.get_num_threads()} threads, median of {a.steps} steps after {a.warmup} warm-up")
    for r in rows:
        if r["kind"] == "step":
            ph = ", ".join(f"{k} {v:.4f} s" for k, v in r["phases"].items())
            print(f"  {r['aggregator']:<8} step {r['images']} images ({'+'.join(r['terms'])}): "
                  f"{r['seconds']:.4f} s ({ph}), loss {r['loss']:.4f}")
        else:
            print(f"  {r['aggregator']:<8} eval {r['frames']} frames: {r['seconds']:.4f} s "
                  f"(describe {r['describe']:.4f} s, score {r['score']:.4f} s), R@100P {r['r100p']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
