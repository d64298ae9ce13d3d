"""Where the step chunk's compile goes: its XLA fusions counted per source function.

XLA on the CPU emits and optimises one LLVM function per fusion, so the number of fusions a
piece of code lowers to is a guide to its share of the chunk's compile time (trace, lower
and compile: 13–20 s in 3D, 11–16 s in 2D for the `bench_compile.py` scenario on the
2-core CI machine, ~30 ms per fusion). The chunk (`granjax.dem.run._chunk_jit`, with the in-chunk list rebuild) is
compiled for `bench_compile.scenario`; each fusion of the optimised HLO is attributed, via
its stack frame, to the innermost granjax (or jax-md) function that produced it. It is a
guide, not a benchmark: fusions differ in size, and compile times are in `bench_compile.py`.

    python benchmarks/profile_compile.py --dim 3
    python benchmarks/profile_compile.py --dim 2 --depth 2 --hlo chunk2.hlo
"""

from __future__ import annotations

import argparse
import collections
import importlib
import os
import re
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

SECTIONS = ("FileNames", "FunctionNames", "FileLocations", "StackFrames")
#: Source files whose functions are named in the attribution (others are skipped over).
OWN = re.compile(r"/(granjax|jax_md)/")


def _tables(hlo: str):
    """The HLO text's stack-frame tables: {frame id: (file location id, parent frame id)},
    {file location id: (file, function)}."""
    sec, cur = {s: {} for s in SECTIONS}, None
    for line in hlo.splitlines():
        if line in SECTIONS:
            cur = line
        elif cur and re.match(r"^\d+ ", line):
            i, rest = line.split(" ", 1)
            sec[cur][int(i)] = rest
        else:
            cur = None
    files = {k: v.strip('"') for k, v in sec["FileNames"].items()}
    funcs = {k: v.strip('"').split(".<locals>")[0] for k, v in sec["FunctionNames"].items()}
    locs = {}
    for k, v in sec["FileLocations"].items():
        m = re.search(r"file_name_id=(\d+) function_name_id=(\d+)", v)
        locs[k] = (files[int(m.group(1))], funcs[int(m.group(2))])
    frames = {}
    for k, v in sec["StackFrames"].items():
        m = re.search(r"file_location_id=(\d+)(?: parent_frame_id=(\d+))?", v)
        frames[k] = (int(m.group(1)), int(m.group(2) or 0))
    return frames, locs


def fusions_by_function(hlo: str, depth: int = 1) -> collections.Counter:
    """Fusion count per call chain of the ``depth`` innermost granjax / jax-md functions."""
    frames, locs = _tables(hlo)
    out = collections.Counter()
    for line in hlo.splitlines():
        if " fusion(" not in line:
            continue
        m = re.search(r"stack_frame_id=(\d+)", line)
        fid, seen, names = int(m.group(1)) if m else 0, set(), []
        while fid and fid not in seen:  # innermost frame first
            seen.add(fid)
            loc, fid = frames[fid]
            path, fn = locs[loc]
            if OWN.search(path):
                name = f"{os.path.splitext(os.path.basename(path))[0]}.{fn}"
                if not names or names[-1] != name:
                    names.append(name)
        out[" < ".join(names[:depth]) or "(no granjax frame)"] += 1
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, default=3, choices=(2, 3))
    ap.add_argument("--depth", type=int, default=1, help="functions per call chain")
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--hlo", default=None, help="also write the optimised HLO here")
    a = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    from bench_compile import scenario

    run_mod = importlib.import_module("granjax.dem.run")
    s, tmpl, p, bp, c = scenario(a.dim)
    t0 = time.perf_counter()
    low = run_mod._chunk_jit.lower(s, c, tmpl, p, 500, bp.device_carry(), n=500)
    t1 = time.perf_counter()
    hlo = low.compile().as_text()
    t2 = time.perf_counter()
    if a.hlo:
        with open(a.hlo, "w") as f:
            f.write(hlo)
    counts = fusions_by_function(hlo, a.depth)
    print(f"dim={a.dim}: trace+lower {t1 - t0:.2f} s, compile {t2 - t1:.2f} s, "
          f"{sum(counts.values())} fusions")
    for name, k in counts.most_common(a.top):
        print(f"{k:5d}  {name}")


if __name__ == "__main__":
    main()
