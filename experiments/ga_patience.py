"""What a stall rule (`GAParams.patience`) would change in the thesis GA of §5.1.

Runs the thesis GA (population 50, at most 500 generations, no stall rule)
on ``--n`` targets drawn from the sweep grid (R 0.2–1, C 0.7–1, A 0.2–1,
step 0.1), then reads every clone's best-cost history: a GA with
``patience = k`` stops at the first generation g ≥ k whose best cost is not
below that of generation g − k, so from the full history one knows exactly
where it would have stopped and whether it would still have succeeded (the
GA's decisions before the stop are the same: stopping only truncates).
Prints, per k, the clones lost (successes that come after the stop), and
the evaluations saved. Writes the histories to ``--out`` (.npz).

    python experiments/ga_patience.py --n 64 --out runs/ga_patience.npz
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from granjax.cloning import clone_stream


def stop_generation(history: np.ndarray, k: int) -> int:
    """Generation at which a GA with patience k stops (len - 1 if never)."""
    for g in range(k, len(history)):
        if not history[g] < history[g - k]:
            return g
    return len(history) - 1


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pool", type=int, default=64)
    ap.add_argument("--out", default="runs/ga_patience.npz")
    ap.add_argument("--patience", type=int, nargs="*", default=[25, 50, 75, 100, 150, 200])
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    targets = np.stack([rng.integers(2, 11, args.n) / 10, rng.integers(7, 11, args.n) / 10,
                        rng.integers(2, 11, args.n) / 10], 1)
    res = {}
    t0 = time.perf_counter()
    clone_stream([tuple(t) for t in targets], seeds=list(range(args.n)), pool=args.pool,
                 on_result=lambda k, r: res.__setitem__(k, r))
    wall = time.perf_counter() - t0
    res = [res[k] for k in range(args.n)]
    tol = res[0].params.tolerance
    hist = [r.cost_history for r in res]
    ok = np.array([r.success for r in res])
    gens = np.array([r.generations for r in res])
    print(f"{args.n} clones, thesis GA, {wall:.0f} s wall; {ok.sum()} succeeded; "
          f"generations of successes: median {np.median(gens[ok]):.0f}, max {gens[ok].max()}")
    print(f"{'patience':>8} {'lost':>5} {'generations':>12} {'saved':>6}")
    for k in args.patience:
        stop = np.array([stop_generation(h, k) for h in hist])
        lost = int(np.sum(ok & (stop < gens)))
        print(f"{k:>8} {lost:>5} {stop.sum():>12} {1 - stop.sum() / gens.sum():>6.1%}")
    L = max(len(h) for h in hist)
    H = np.full((args.n, L), np.nan)
    for i, h in enumerate(hist):
        H[i, :len(h)] = h
    np.savez(args.out, targets=targets, success=ok, generations=gens, history=H, wall_s=wall,
             tolerance=tol)


if __name__ == "__main__":
    main()
