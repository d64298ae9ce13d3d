"""Overlaps in YADE's rest states, as each granjax point law sees them (diagnostic, float64).

YADE 2023's level-set contact is one-sided: only the lower id's nodes are tested against the
other grain's level set (peer README §3.8). An overlap that only the other grain's nodes
reach (its surface between the first grain's nodes, or an elongated tip) carries no force,
so grains can sink into each other. This script loads YADE's exported rest states
(``../shared/peers/yade/states``) into granjax and evaluates the same state with

* ``master_slave``: YADE's own rule (`granjax.dem.laws`), so its contacts are the ones YADE
  saw, and
* ``point``: the deepest node of both directions (granjax's point law),

and prints, per state, the grain–grain contacts (Z_gg = 2 C / N), the mean and largest
overlap of each, and the pairs only the two-sided search finds. The static overlap under
one grain's weight, m g / k_n, is printed for scale. A diagnostic: nothing is timed.

    python -m benchmarks.yade_overlaps [--states ellipsoid_N200_R1 sphere_N200_R1 ...] [--which final]
    python -m benchmarks.yade_overlaps --quick      # sphere_N100_R1 only
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from benchmarks import common
from benchmarks import yade_scenario as ys

PEER = ys.PEER
DEFAULT = ["sphere_N100_R1", "sphere_N200_R1", "sphere_N400_R1", "ellipsoid_N100_R1",
           "ellipsoid_N200_R1", "ellipsoid_N400_R1"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", nargs="+", default=DEFAULT,
                    help="export names under ../shared/peers/yade/states (without .npz)")
    ap.add_argument("--peer", default=PEER, help="the peer folder")
    ap.add_argument("--which", choices=("rest", "final"), default="rest",
                    help="the exported state: at rest, or at the end of the run (YADE's "
                         "final_contacts_gg counts that one)")
    ap.add_argument("--quick", action="store_true", help="sphere_N100_R1 only")
    a = ap.parse_args()
    if a.quick:
        a.states = ["sphere_N100_R1"]
    common.set_precision("float64")
    import jax
    from granjax import dem

    common.print_header("yade_overlaps", peer=a.peer, which=a.which)

    cf_jit = jax.jit(dem.contact_forces)
    print("| state | law | Z_gg | contacts | mean overlap, m | max overlap, m | "
          "pairs only the two-sided search finds | m g / k_n, m |")
    print("|---|---|---|---|---|---|---|---|")
    for name in a.states:
        path = os.path.join(a.peer, "states", name + ".npz")
        if not os.path.exists(path):
            raise SystemExit(f"{path}: no such export (see --peer and --states)")
        sc = ys.load(path)
        tm = ys.template(sc)
        x, q, v, w = ys.exported_state(sc, a.which)
        st = dem.init_state(x, tm, orientation=q, v=v, w=w)
        seen = {}
        for law in ("master_slave", "point"):
            pr = ys.params(sc, law)
            bp = dem.BroadPhase(tm, skin=0.1 * sc.r_eq, verbose=False)
            cf = cf_jit(st, bp.build(st, pr), tm, pr)
            pairs, ov = np.asarray(cf.pairs), np.asarray(cf.overlap)
            real = (pairs[:, 0] < sc.n_grains) & (ov > 0)
            seen[law] = {tuple(p) for p in pairs[real]}
            o = ov[real]
            extra = (len(seen["point"] - seen["master_slave"]) if law == "point" else "–")
            print(f"| {name} | {law} | {2 * real.sum() / sc.n_grains:.3f} | {real.sum()} | "
                  f"{o.mean():.3g} | {o.max():.3g} | {extra} | "
                  f"{sc.mass * float(sc.params.get('G', ys.G)) / float(pr.k_n):.3g} |",
                  flush=True)


if __name__ == "__main__":
    main()
