"""Before/after: `bench_dem` and `bench_yade` (granjax side) on two source trees, alternated.

Each case runs old, new, old, new, ... (``--rounds`` rounds, one process per case and tree),
each process with its own tree as working directory and ``PYTHONPATH``, so each imports its
own granjax (checked before the first case) and runs its own benchmark scripts: a tree with
``benchmarks/__init__.py`` as ``python -m benchmarks.bench_dem``, an older tree (scripts not
yet a package, the API before the engine's restructuring) as ``python
benchmarks/bench_dem.py``. The command-line options used exist in both.

Printed: one line per process, then a table per benchmark of steps/s per round, the ratio
new/old of the medians over rounds, and compile time apart:

* ``bench_dem`` (dense lattice, fixed list, ``--dem-steps`` steps): steps/s of the best of
  2 timed calls (all the older script reports; the current one makes an untimed warm-up
  call first); compile = trace + lower + compile of the chunk;
* ``bench_yade`` (YADE's exported rest states, ``--skip-yade``): steps/s of the median of
  ``--yade-repeat`` runs; compile = the first chunk's time beyond the steady rate plus the
  setup's first call beyond its second.

Default case set: bench_dem 2D N = 900 and 3D N = 200, float32 (docs/benchmarks.md's
table); bench_yade spheres and ellipsoids at N = 100 and 400, point law float32, and
YADE's master–slave rule float32 at N = 400 (docs/benchmarks_yade.md). Records are appended
to ``--out`` (JSON lines).

    python -m benchmarks.compare_trees --old /work/golden/old              # full size (long)
    python -m benchmarks.compare_trees --old /work/golden/old --quick      # smallest sizes
    python -m benchmarks.compare_trees --old ../old --new . --rounds 3 --only dem
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

DEM_CASES = ["2:900:float32", "3:200:float32"]
YADE_CASES = ["point:float32", "master_slave:float32:400"]
QUICK_DEM = ["2:100:float32"]
QUICK_YADE = ["point:float32"]
_OLD_DEM = re.compile(r"(\d)D N=\s*(\d+) (float\d+) .*?compile ([\d.]+) s, ([\d.]+) steps/s")


def is_package(tree: str) -> bool:
    return os.path.exists(os.path.join(tree, "benchmarks", "__init__.py"))


def command(tree: str, script: str, args) -> list:
    """The command line of benchmark ``script`` in ``tree``'s own layout."""
    if is_package(tree):
        return [sys.executable, "-m", f"benchmarks.{script}", *map(str, args)]
    return [sys.executable, os.path.join("benchmarks", f"{script}.py"), *map(str, args)]


def env_of(tree: str) -> dict:
    return {**os.environ, "PYTHONPATH": tree, "PYTHONUNBUFFERED": "1"}


def granjax_of(tree: str) -> str:
    """The granjax package a process started in ``tree`` imports."""
    out = subprocess.run([sys.executable, "-c", "import os, granjax; "
                          "print(os.path.dirname(os.path.realpath(granjax.__file__)))"],
                         cwd=tree, env=env_of(tree), capture_output=True, text=True, check=True)
    return out.stdout.strip()


def run(tree: str, script: str, args, timeout: float) -> tuple[str, float]:
    """(stdout + stderr, wall s) of one benchmark process in ``tree``."""
    t0 = time.perf_counter()
    try:
        p = subprocess.run(command(tree, script, args), cwd=tree, env=env_of(tree),
                           capture_output=True, text=True, timeout=timeout)
        text = p.stdout + p.stderr
        if p.returncode:
            text += f"\n[exit status {p.returncode}]"
    except subprocess.TimeoutExpired as e:
        text = (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        text += f"\n[killed after {timeout:.0f} s]"
    return text, time.perf_counter() - t0


def parse_records(text: str) -> list:
    return [json.loads(line.split(" ", 1)[1]) for line in text.splitlines()
            if line.startswith("RESULT_JSON ")]


def dem_case(tree: str, case: str, steps: int, timeout: float) -> dict:
    dim, n, dtype = case.split(":")
    args = ["--dim", dim, "--n", n, "--dtype", dtype, "--steps", steps]
    if is_package(tree):  # best of 2 timed calls, as the older script (which has no --repeat)
        args += ["--repeat", 2]
    text, wall = run(tree, "bench_dem", args, timeout)
    recs = [r for r in parse_records(text) if r.get("bench") == "bench_dem"]
    if recs:
        r = recs[-1]
        return dict(steps_per_s=r["steps_per_s_best"],
                    compile_s=(r.get("lower_s") or 0.0) + r["compile_s"], wall_s=wall)
    m = _OLD_DEM.search(text)
    if m:  # the older script's line (its compile time includes the lowering)
        return dict(steps_per_s=float(m.group(5)), compile_s=float(m.group(4)), wall_s=wall)
    return dict(error=text.strip()[-600:], wall_s=wall)


def yade_case(tree: str, case: str, steps: int, repeat: int, timeout: float) -> dict:
    shape, n, spec = case.split()  # "sphere 100 point:float32"
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "results.jsonl")
        text, wall = run(tree, "bench_yade", [
            "--skip-yade", "--settle", "--shapes", shape, "--n", n, "--cases", spec,
            "--steps", steps, "--repeat", repeat, "--out", out], timeout)
        recs = []
        if os.path.exists(out):
            with open(out) as fh:
                recs = [json.loads(line) for line in fh if line.strip()]
    recs = [r for r in recs if r.get("code") == "granjax"]
    if recs and "error" not in recs[0]:
        r = recs[0]
        return dict(steps_per_s=r["steps_per_s"], compile_s=r["compile_s"],
                    setup_s=r.get("setup_s"), wall_s=wall)
    err = recs[0]["error"] if recs else text.strip()[-600:]
    return dict(error=err, wall_s=wall)


def yade_cases(cases: list, ns: list, shapes: list) -> list:
    """'SHAPE N LAW:DTYPE' for every shape, N and case (a case LAW:DTYPE:N,... only at its N)."""
    out = []
    for shape in shapes:
        for n in ns:
            for c in cases:
                parts = c.split(":")
                if len(parts) == 3 and n not in [int(v) for v in parts[2].split(",")]:
                    continue
                out.append(f"{shape} {n} {parts[0]}:{parts[1]}")
    return out


def table(title: str, rows: dict, rounds: int) -> None:
    print(f"\n### {title}\n")
    print("| case | old steps/s | new steps/s | new/old | old compile s | new compile s |")
    print("|---|---|---|---|---|---|")
    for case, res in rows.items():
        cells = []
        med = {}
        for side in ("old", "new"):
            rs = res[side]
            ok = [r["steps_per_s"] for r in rs if "error" not in r]
            med[side] = statistics.median(ok) if ok else None
            cells.append(", ".join(f"{r['steps_per_s']:.1f}" if "error" not in r else "error"
                                   for r in rs))
        ratio = (f"{med['new'] / med['old']:.2f}" if med["old"] and med["new"] else "–")
        comp = [", ".join(f"{r['compile_s']:.1f}" for r in res[s] if "error" not in r) or "–"
                for s in ("old", "new")]
        print(f"| {case} | {cells[0]} | {cells[1]} | {ratio} | {comp[0]} | {comp[1]} |")
    print(f"\n(per round, in order; new/old: ratio of the medians over {rounds} round(s))")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[1:]))
    ap.add_argument("--old", required=True, help="the older source tree (e.g. a git worktree)")
    ap.add_argument("--new", default=".", help="the newer source tree (default: this one)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--only", choices=("dem", "yade"))
    ap.add_argument("--dem-cases", nargs="+", default=None, help="DIM:N:DTYPE; default "
                    + " ".join(DEM_CASES))
    ap.add_argument("--dem-steps", type=int, default=100)
    ap.add_argument("--yade-cases", nargs="+", default=None,
                    help="LAW:DTYPE[:N,...] as bench_yade --cases; default " + " ".join(YADE_CASES))
    ap.add_argument("--yade-n", type=int, nargs="+", default=[100, 400])
    ap.add_argument("--yade-shapes", nargs="+", default=["sphere", "ellipsoid"])
    ap.add_argument("--yade-steps", type=int, default=500)
    ap.add_argument("--yade-repeat", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=1800, help="per process, s")
    ap.add_argument("--quick", action="store_true",
                    help="2D N = 100 (20 steps) and spheres N = 50 (100 steps, 1 run), point law")
    ap.add_argument("--out", default=None, help="JSON lines (default runs/compare_trees/*.jsonl)")
    a = ap.parse_args()
    old, new = os.path.realpath(a.old), os.path.realpath(a.new)
    if a.quick:
        a.dem_cases = a.dem_cases or QUICK_DEM
        a.yade_cases = a.yade_cases or QUICK_YADE
        a.dem_steps, a.yade_n, a.yade_shapes = 20, [50], ["sphere"]
        a.yade_steps, a.yade_repeat = 100, 1
    dem_list = a.dem_cases or DEM_CASES
    yade_list = yade_cases(a.yade_cases or YADE_CASES, a.yade_n, a.yade_shapes)
    out = a.out or os.path.join(new, "runs", "compare_trees",
                                time.strftime("%Y%m%dT%H%M%S") + ".jsonl")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    trees = {"old": old, "new": new}
    load = os.getloadavg()
    print(f"# compare_trees: old {old}, new {new}; {a.rounds} round(s), old/new alternated; "
          f"{os.cpu_count()} cores, load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}", flush=True)
    for side, tree in trees.items():
        g = granjax_of(tree)
        layout = "python -m benchmarks.X" if is_package(tree) else "python benchmarks/X.py"
        commit = subprocess.run(["git", "-C", tree, "rev-parse", "--short", "HEAD"],
                                capture_output=True, text=True).stdout.strip()
        print(f"# {side}: granjax {g}, commit {commit or '?'}, scripts {layout}", flush=True)
        if os.path.realpath(os.path.dirname(g)) != tree:
            raise SystemExit(f"{side} tree {tree} imports granjax from {g}: not its own")
    results = {"bench_dem": {}, "bench_yade": {}}
    jobs = []
    if a.only != "yade":
        jobs += [("bench_dem", c) for c in dem_list]
    if a.only != "dem":
        jobs += [("bench_yade", c) for c in yade_list]
    t_all = time.perf_counter()
    with open(out, "a") as fh:
        for rnd in range(a.rounds):
            for bench, case in jobs:
                for side, tree in trees.items():
                    if bench == "bench_dem":
                        r = dem_case(tree, case, a.dem_steps, a.timeout)
                    else:
                        r = yade_case(tree, case, a.yade_steps, a.yade_repeat, a.timeout)
                    r.update(bench=bench, case=case, side=side, tree=tree, round=rnd + 1)
                    results[bench].setdefault(case, {"old": [], "new": []})[side].append(r)
                    fh.write(json.dumps(r) + "\n")
                    fh.flush()
                    msg = (f"error: {r['error'][-300:]}" if "error" in r else
                           f"{r['steps_per_s']:.1f} steps/s, compile {r['compile_s']:.1f} s")
                    print(f"# round {rnd + 1} {bench} {case} {side}: {msg} "
                          f"(process {r['wall_s']:.0f} s)", flush=True)
    for bench, rows in results.items():
        if rows:
            what = ("dense lattice, steps/s of the best call" if bench == "bench_dem" else
                    "YADE rest states, granjax side, steps/s of the median run")
            table(f"{bench} ({what})", rows, a.rounds)
    load = os.getloadavg()
    print(f"\n# total {time.perf_counter() - t_all:.0f} s; load at the end {load[0]:.2f} "
          f"{load[1]:.2f} {load[2]:.2f}; records appended to {out}")


if __name__ == "__main__":
    main()
