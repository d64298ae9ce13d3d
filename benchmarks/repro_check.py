"""Bit reproducibility of a `dem.run`: the fingerprint of its final state, and a comparison.

Runs a float32 (by default) `dem.run` of ``--steps`` steps on a scenario with contacts,
walls and list rebuilds (`benchmarks.scenarios.walled_pile`, 3D: eight spheres falling in a
walled box; and `benchmarks.scenarios.dense_lattice`, 3D N = 64, whose every pair is in
contact) and prints the SHA-256 of the final positions, velocities, orientations and spins
(their bytes), one ``RESULT_JSON`` line per scenario. Two processes that print the same
fingerprints ran bit-identically. A check, not a benchmark: nothing is timed.

On a GPU, scatter-adds (the segment sums of the contact forces) are non-deterministic
unless ``XLA_FLAGS=--xla_gpu_deterministic_ops=true``; benchmarks/gpu_check.sh runs this
twice with that flag and compares.

    python -m benchmarks.repro_check --out /tmp/a.json          # --quick: 50 steps
    python -m benchmarks.repro_check --out /tmp/b.json
    python -m benchmarks.repro_check --compare /tmp/a.json /tmp/b.json    # exit 1 if they differ
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys

import numpy as np

from benchmarks import common


def fingerprint(state) -> str:
    h = hashlib.sha256()
    for a in (state.x, state.v, state.orientation, state.w):
        h.update(np.ascontiguousarray(np.asarray(a)).tobytes())
    return h.hexdigest()


def run_case(name: str, steps: int) -> dict:
    from granjax import dem
    from benchmarks.scenarios import dense_lattice, walled_pile

    if name == "walled_pile":
        s, tmpl, p, _, _ = walled_pile(3)
    else:
        s, tmpl, p = dense_lattice(3, 64)
    s, c, info = dem.run(s, tmpl, p, n_steps=steps, rest=None, chunk=min(steps, 250),
                         checks=dem.Checks(dt=False, overlap=False), verbose=False)
    return dict(bench="repro_check", case=name, steps=info.steps, rebuilds=info.rebuilds,
                sha256=fingerprint(s), x_sum=float(np.asarray(s.x, np.float64).sum()))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--quick", action="store_true", help="50 steps")
    ap.add_argument("--out", help="write the fingerprints here (JSON)")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"),
                    help="compare two --out files; exit status 1 if they differ")
    a = ap.parse_args()
    if a.quick:
        a.steps = 50
    if a.compare:
        recs = []
        for path in a.compare:
            with open(path) as fh:
                recs.append({r["case"]: r["sha256"] for r in json.load(fh)["results"]})
        same = recs[0] == recs[1]
        for case in sorted(set(recs[0]) | set(recs[1])):
            print(f"{case}: {'identical' if recs[0].get(case) == recs[1].get(case) else 'DIFFER'} "
                  f"({recs[0].get(case, '-')[:16]} / {recs[1].get(case, '-')[:16]})")
        print("bit-reproducible" if same else "NOT bit-reproducible")
        sys.exit(0 if same else 1)
    common.set_precision(a.dtype)
    machine = common.print_header("repro_check", dtype=a.dtype, steps=a.steps)
    results = []
    for name in ("walled_pile", "dense_lattice"):
        r = dict(run_case(name, a.steps), dtype=a.dtype)
        print(f"{name}: {r['steps']} steps, {r['rebuilds']} rebuilds, sha256 {r['sha256']}",
              flush=True)
        common.emit(r)
        results.append(r)
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(dict(machine=machine, results=results), fh, indent=1)


if __name__ == "__main__":
    main()
