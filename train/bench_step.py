"""Time one training step (forward, loss, backward, Adam) in the variants train.py offers and
compare their gradients with the f32, fully differentiated step, on the same pairs and weights.

    python train/bench_step.py --weights weights/makegnn_rootsift.safetensors \
        --cache train/cache/pairs/n512_s0_p4_d2 --n 1024 --threads 2 --reps 5

Variants: f32 or bf16 autocast (``--amp bf16``) x every Sinkhorn iteration differentiated or only
the last T (``--sinkhorn-grad-iters T``), the undifferentiated ones in the scaling form
(``--sinkhorn-free scaling``, train.py's default) and, for bf16, also in the log domain.
Rounds alternate the variants, so machine noise hits them alike; the table gives each one's
median s/step over the rounds, its ratio to the f32 full step's median, the loss, and the cosine
between its parameter gradient and the f32 full one's (mean over the rounds; each round uses
another batch of ``--batch`` pairs of the cache). The learning rate is 0, so the weights stay
as loaded and every round compares like with like.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import data as D  # noqa: E402
import model as M  # noqa: E402
import train as T  # noqa: E402
from export import load_model  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default="weights/makegnn_rootsift.safetensors")
    ap.add_argument("--cache", required=True, help="a pair shard dir (data.py gen)")
    ap.add_argument("--n", type=int, default=1024, help="keypoints per image of that cache")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5, help="rounds (one step per variant each)")
    ap.add_argument("--grad-iters", default="10", help="T values to time, e.g. 5,10,25")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.weights)
    T.set_train_mode(model, bn_frozen=True)
    k = max(1, round(args.n * 128 / 1000))
    need = args.batch * args.reps
    pairs: list[dict] = []
    for s in range((need + D.SHARD - 1) // D.SHARD):
        sh = np.load(D.shard_path(args.cache, s))  # as made, whatever its seed
        if int(sh["meta"][1]) != args.n:
            raise SystemExit(f"{args.cache} holds n = {int(sh['meta'][1])} pairs, not {args.n}")
        pairs += D.shard_pairs({k: sh[k] for k in sh.files})
    opt = torch.optim.Adam(model.parameters(), lr=0.0)
    variants = [("f32", 0, "log")] + [(amp, int(t), "scaling") for amp in ("f32", "bf16")
                                      for t in args.grad_iters.split(",")]
    variants += [("bf16", int(t), "log") for t in args.grad_iters.split(",")] + [("bf16", 0, "log")]
    variants = list(dict.fromkeys(variants))
    times: dict = {v: [] for v in variants}
    cos: dict = {v: [] for v in variants}
    loss: dict = {v: [] for v in variants}
    for r in range(args.reps):
        batch = T.to_batch(pairs[r * args.batch:(r + 1) * args.batch])
        ref = None
        for v in variants:
            amp, gi, free = v
            M.SINKHORN_GRAD_ITERS, M.SINKHORN_FREE = gi, free
            t0 = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp == "bf16"):
                out = model(batch, k=k, sinkhorn_iters=100)
                lo, _ = T.compute_loss(out, batch)
            opt.zero_grad(set_to_none=True)
            lo.backward()
            opt.step()
            times[v].append(time.perf_counter() - t0)
            g = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
            g = g.double()
            if ref is None:
                ref = g
            cos[v].append(float(torch.dot(g, ref) / (g.norm() * ref.norm())))
            loss[v].append(lo.item())
    M.SINKHORN_GRAD_ITERS = 0
    base = statistics.median(times[variants[0]])
    print(f"{args.reps} rounds, batch {args.batch}, n={args.n}, k={k}, {args.threads} threads, "
          f"{args.weights}")
    print("| variant | median s/step | vs f32 full | loss (mean) | gradient cosine vs f32 full |")
    print("|---|---|---|---|---|")
    for v in variants:
        amp, gi, free = v
        name = f"{amp}, Sinkhorn " + ("all 100 iterations differentiated" if gi == 0
                                      else f"last {gi} differentiated, the others {free}")
        med = statistics.median(times[v])
        print(f"| {name} | {med:.2f} | {base / med:.2f}x | {statistics.mean(loss[v]):.4f} | "
              f"{statistics.mean(cos[v]):.4f} |")


if __name__ == "__main__":
    main()
