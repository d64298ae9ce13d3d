"""Where the step chunk's compile goes: its XLA fusions counted per source function.

XLA on the CPU emits and optimises one LLVM function per fusion, so the number of fusions a
piece of code lowers to is a guide to its share of the chunk's compile time. The chunk
(`granjax.dem.run.run_chunk`, with the in-chunk list rebuild) is lowered and compiled for
`benchmarks.scenarios.walled_pile` (the `bench_compile` scenario, float64), trace + lower
and compile timed apart; each fusion of the optimised HLO is attributed, via its stack
frame, to the innermost granjax (or jax-md) function that produced it. It is a guide, not a
benchmark: fusions differ in size, and compile times are `bench_compile`'s.

    python -m benchmarks.profile_compile --dim 3
    python -m benchmarks.profile_compile --quick        # 2D, a 50-step chunk
    python -m benchmarks.profile_compile --dim 2 --depth 2 --hlo chunk2.hlo
"""

from __future__ import annotations

import argparse
import collections
import os
import re

from benchmarks import common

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
    ap.add_argument("--chunk", type=int, default=500, help="steps of the compiled chunk")
    ap.add_argument("--quick", action="store_true", help="2D, a 50-step chunk")
    a = ap.parse_args()
    if a.quick:
        a.dim, a.chunk = 2, 50
    common.set_precision("float64")
    from granjax.dem.run import run_chunk
    from benchmarks.scenarios import walled_pile

    common.print_header("profile_compile", dim=a.dim, chunk=a.chunk)
    s, tmpl, p, bp, c = walled_pile(a.dim)
    compiled, lower_s, compile_s = common.compile_jit(run_chunk, s, c, tmpl, p, a.chunk,
                                                      bp.device_carry(), n=a.chunk)
    hlo = compiled.as_text()
    if a.hlo:
        with open(a.hlo, "w") as f:
            f.write(hlo)
    counts = fusions_by_function(hlo, a.depth)
    print(f"dim={a.dim}: trace+lower {lower_s:.2f} s, compile {compile_s:.2f} s, "
          f"{sum(counts.values())} fusions")
    common.emit(dict(bench="profile_compile", dim=a.dim, chunk=a.chunk, lower_s=lower_s,
                     compile_s=compile_s, fusions=sum(counts.values()),
                     top=counts.most_common(a.top)))
    for name, k in counts.most_common(a.top):
        print(f"{k:5d}  {name}")


if __name__ == "__main__":
    main()
