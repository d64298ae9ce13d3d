"""Merge the per-seed results of several ``packing`` run folders (seeds run in parallel processes).

    python experiments/merge_packing_runs.py runs/t51/seedsA runs/t51/seedsB [--out merged.json]

Prints a markdown table (seed, φ, Z, steps, wall time, rest flag) and the mean and
sample standard deviation of φ and Z over all seeds (P4); ``--out`` writes them as
JSON (atomically). A seed present in two folders is an error (the runs overlap).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def merge(folders) -> dict:
    rows = {}
    for folder in folders:
        path = Path(folder) / "results.json"
        if not path.exists():
            raise SystemExit(f"{path}: no results.json (is {folder} a packing run folder?)")
        per_seed = json.loads(path.read_text()).get("per_seed", {})
        for seed, r in per_seed.items():
            if seed in rows:
                raise SystemExit(f"seed {seed} appears in two run folders ({folder})")
            rows[seed] = {k: r[k] for k in ("phi", "Z", "steps", "wall_s", "reached_rest",
                                             "n_rve", "compile_s_estimate")} | {"run": str(folder)}
    if not rows:
        raise SystemExit("no finished seeds in " + ", ".join(map(str, folders)))
    phi = np.array([r["phi"] for r in rows.values()])
    z = np.array([r["Z"] for r in rows.values()])
    ddof = 1 if len(rows) > 1 else 0
    return {"per_seed": rows, "n_seeds": len(rows), "phi_mean": float(phi.mean()),
            "phi_std": float(phi.std(ddof=ddof)), "Z_mean": float(z.mean()),
            "Z_std": float(z.std(ddof=ddof)), "std": "sample (ddof = 1)" if ddof else "n/a"}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    m = merge(a.folders)
    print("| seed | φ | Z | steps to rest | wall (s) | at rest | grains in RVE |")
    print("|---|---|---|---|---|---|---|")
    for seed in sorted(m["per_seed"], key=int):
        r = m["per_seed"][seed]
        print(f"| {seed} | {r['phi']:.4f} | {r['Z']:.3f} | {r['steps']:,} | {r['wall_s']:.0f} | "
              f"{'yes' if r['reached_rest'] else 'no'} | {r['n_rve']} |")
    print(f"\nφ = {m['phi_mean']:.4f} ± {m['phi_std']:.4f}, Z = {m['Z_mean']:.3f} ± {m['Z_std']:.3f} "
          f"(mean ± {m['std']} std over {m['n_seeds']} seeds)")
    if a.out:
        from granjax.io.results import atomic_write

        text = json.dumps(m, indent=2)
        atomic_write(Path(a.out), text, binary=False)


if __name__ == "__main__":
    sys.exit(main())
