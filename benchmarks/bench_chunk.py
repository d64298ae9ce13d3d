"""Time per step of the run driver's compiled chunk on YADE's dense N = 100 rest states.

The program `dem.run` compiles (`run._chunk`: the scanned step with the in-place list
rebuild), 100 steps, best of 3, for the states exported in ../shared/peers/yade. For an A/B
between two source trees, run it once per tree in one command (an editable install is not
overridden by PYTHONPATH; the tree is put first on sys.path):

    python benchmarks/bench_chunk.py .            # this tree
    python benchmarks/bench_chunk.py /tmp/old     # a `git worktree` of another commit
    SHAPES=sphere LAWS="point node" python benchmarks/bench_chunk.py .
    NS="100 400" LAWS="point master_slave" python benchmarks/bench_chunk.py .

``NS``: the grain counts whose rest states are loaded (``_R1``; 100 by default).
"""
import importlib
import os
import sys
import time


def main():
    repo = os.path.abspath(sys.argv[1] if len(sys.argv) > 1 else ".")
    sys.path.insert(0, repo)
    sys.path.insert(0, os.path.join(repo, "benchmarks"))
    import jax

    import bench_yade
    import yade_scenario as ys
    from granjax import dem

    run_mod = importlib.import_module("granjax.dem.run")
    assert run_mod.__file__.startswith(repo), f"granjax imported from {run_mod.__file__}"
    cases = [(shape, int(n)) for n in os.environ.get("NS", "100").split()
             for shape in os.environ.get("SHAPES", "sphere ellipsoid").split()]
    for shape, n_grains in cases:
        sc = ys.load(bench_yade.state_file(shape, n_grains))
        tm = ys.template(sc)
        x, q, v, w = ys.exported_state(sc, "rest")
        for law in os.environ.get("LAWS", "point node").split():
            pr = ys.params(sc, law)
            st = dem.init_state(x, tm, orientation=q, v=v, w=w)
            st, c, info = dem.run(st, tm, pr, n_steps=0, until_rest=False, check_dt=False,
                                  verbose=False, chunk=100)  # buffers sized, forces refreshed
            carry = info.broad_phase.device_carry()
            best = float("inf")
            for i in range(4):  # call 0 may compile: not counted
                t = time.perf_counter()
                jax.block_until_ready(run_mod._chunk_jit(st, c, tm, pr, 100, carry, n=100))
                if i:
                    best = min(best, time.perf_counter() - t)
            bp = info.broad_phase
            print(f"{os.path.basename(repo)} {shape} N={n_grains} {law}: {best * 10:.2f} ms/step "
                  f"(best of 3 × 100 steps; buffers: blocks {bp.block_capacity}, cover "
                  f"{bp.cover_capacity}, nodes {bp.node_capacity})", flush=True)


if __name__ == "__main__":
    main()
