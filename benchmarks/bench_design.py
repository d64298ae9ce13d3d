"""Shape-design gradients against the forward jam: wall time of `design.jam` and of the adjoint.

2D ellipses of the differentiable family ``shapes.ellipse(area=π/4, n_nodes=64,
min_aspect=0.4)`` at aspect ratio A = 0.7, float64 on the CPU, jammed under
``JamSetup(pressure=1e-4, force_tol=1e-8, pressure_tol=1e-8, max_steps=1e6, chunk=1e4)``.
For each N of ``--sizes``:

1. forward: ``design.jam(fam(A), [N], setup, key=PRNGKey(0))`` — the first call (tracing
   and compiling the minimiser included) — then a second call at A + 1e-3 from the same key
   with the first packing's buffer capacities (``jam(..., capacities=prev.contacts.capacities)``,
   as `granjax.design.implicit.DifferentiableJam` does), which finds the compiled minimiser
   warm. Wall time, FIRE steps, converged, φ and Z (`design.measures`), steps/s.
2. gradient: ``implicit_vjp(jammed, fam, A, {"phi": 1.0})`` on the first packing (compiles
   the adjoint program), then on the second (at A + 1e-3, warm); gradient / forward of the
   warm calls.
3. N = 64 only (``--no-vg`` skips it): ``jax.value_and_grad(lambda a: dj(a)["phi"])`` of a
   ``DifferentiableJam(fam, [64], setup, key=PRNGKey(0))``, at A and then A + 1e-3. It runs
   after 1–2 in the same process, so the minimiser and adjoint are already compiled for
   N = 64 — unless the buffers of dj's first packing differ.

Every call is timed once (a forward jam at N = 1024 takes many minutes on a 2-core CPU): the
first call stands for the compile (`benchmarks.common.first_and_runs`' convention) and is
kept apart from the second. Whether a call compiled is read from `jax.monitoring`'s compile
events: ``compiles`` in the records counts the XLA programs compiled during the call (every
jit: the minimiser's, the adjoint's and the small ones around them), ``compile_s`` their
backend compile time and ``trace_lower_s`` their tracing and lowering.

    python -m benchmarks.bench_design                     # N = 64 256 1024
    python -m benchmarks.bench_design --quick             # N = 64 (a check that it runs)
    python -m benchmarks.bench_design --sizes 64 256 --budget-s 1200

``--budget-s``: a forward jam still running after this many seconds is abandoned (reported
as not finished; the size's remaining measurements are skipped). It is checked between the
minimiser's calls of ``chunk`` = 10,000 FIRE steps, so a jam overruns it by up to a chunk.
"""

from __future__ import annotations

import argparse
import math
import time

from benchmarks import common

AREA = math.pi * 0.25
SETUP = dict(pressure=1e-4, force_tol=1e-8, pressure_tol=1e-8, max_steps=1_000_000, chunk=10_000)
DELTA = 1e-3


class OverBudget(RuntimeError):
    """A forward jam ran past ``--budget-s``."""


class CompileLog:
    """XLA compiles seen through `jax.monitoring` (trace, lower and backend compile durations):
    ``since(mark)`` gives the compiles and their seconds after ``mark = log.mark()``."""

    TRACE = "/jax/core/compile/jaxpr_trace_duration"
    LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
    COMPILE = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.events = []

    def __call__(self, name, duration, **_):
        if name in (self.TRACE, self.LOWER, self.COMPILE):
            self.events.append((name, float(duration)))

    def mark(self) -> int:
        return len(self.events)

    def since(self, mark: int) -> dict:
        ev = self.events[mark:]
        return {"compiles": sum(1 for k, _ in ev if k == self.COMPILE),
                "compile_s": sum(d for k, d in ev if k == self.COMPILE),
                "trace_lower_s": sum(d for k, d in ev if k in (self.TRACE, self.LOWER))}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 256, 1024], help="grain counts N")
    ap.add_argument("--aspect", type=float, default=0.7, help="aspect ratio A = b/a")
    ap.add_argument("--quick", action="store_true", help="N = 64 only")
    ap.add_argument("--no-vg", action="store_true",
                    help="skip the whole value_and_grad of DifferentiableJam (N = 64)")
    ap.add_argument("--budget-s", type=float, default=None,
                    help="abandon a forward jam still running after this many seconds")
    ap.add_argument("--progress", type=int, default=SETUP["chunk"],
                    help="print a '#' progress line every this many FIRE steps (0: none)")
    a = ap.parse_args()
    if a.quick:
        a.sizes = [64]
    common.set_precision("float64")
    import jax
    import jax.numpy as jnp
    import numpy as np

    from granjax import design
    from granjax.design import implicit, shapes

    A = a.aspect
    setup = design.JamSetup(**SETUP)
    fam = shapes.ellipse(area=AREA, n_nodes=64, min_aspect=0.4)
    common.print_header("bench_design", numpy=np.__version__, sizes=a.sizes, aspect=A,
                        family="ellipse(area=pi/4, n_nodes=64, min_aspect=0.4)", setup=SETUP)

    compiles = CompileLog()
    jax.monitoring.register_event_duration_secs_listener(compiles)

    def forward(n, theta, caps, label):
        t_start = time.perf_counter()
        shown = [0]

        def progress(p):
            el = time.perf_counter() - t_start
            if a.progress and p["steps"] // a.progress > shown[0]:
                shown[0] = p["steps"] // a.progress
                res = ", ".join(f"{r:.2e}" for r in p["residual"])
                print(f"#   N={n} {label}: {p['steps']} steps, {el:.0f} s, residuals {res}, "
                      f"rebuilds {p['rebuilds']}", flush=True)
            if a.budget_s is not None and el > a.budget_s:
                raise OverBudget(f"{p['steps']} steps in {el:.0f} s")

        mark = compiles.mark()
        t0 = time.perf_counter()
        jammed = design.jam(fam(jnp.asarray(theta)), [n], setup=setup, key=jax.random.PRNGKey(0),
                            capacities=caps, progress=progress)
        jax.block_until_ready(jammed.state.x)
        wall = time.perf_counter() - t0
        comp = compiles.since(mark)
        m = design.measures(jammed)
        rec = dict(wall_s=wall, steps=jammed.steps, converged=jammed.converged,
                   steps_per_s=jammed.steps / wall, phi=m["phi"], Z=m["Z"],
                   n_rattlers=m["n_rattlers"], rebuilds=jammed.rebuilds,
                   residual=jammed.residual, capacities=str(jammed.contacts.capacities),
                   **comp)
        return jammed, rec

    def gradient(jammed, theta):
        mark = compiles.mark()
        t0 = time.perf_counter()
        g = implicit.implicit_vjp(jammed, fam, jnp.asarray(theta), {"phi": 1.0})
        g = float(jax.block_until_ready(g))
        wall = time.perf_counter() - t0
        return dict(wall_s=wall, dphi_dA=g, **compiles.since(mark))

    def show(n, what, rec):
        keys = [k for k in ("wall_s", "steps", "steps_per_s", "converged", "phi", "Z",
                            "n_rattlers", "rebuilds", "dphi_dA", "compiles", "compile_s")
                if k in rec]
        parts = []
        for k in keys:
            v = rec[k]
            parts.append(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}")
        print(f"N={n} {what}: " + ", ".join(parts), flush=True)
        common.emit(dict(bench="bench_design", case=what, n=n, **{"aspect": A, **rec}))

    for n in a.sizes:
        print(f"# N = {n}", flush=True)
        try:
            j1, f1 = forward(n, A, None, "forward first")
        except OverBudget as e:
            print(f"N={n} forward first: not finished within --budget-s {a.budget_s} ({e})",
                  flush=True)
            common.emit(dict(bench="bench_design", case="forward first", n=n, aspect=A,
                             finished=False, note=str(e)))
            continue
        show(n, "forward first", f1)
        try:
            j2, f2 = forward(n, A + DELTA, j1.contacts.capacities, "forward second")
        except OverBudget as e:
            print(f"N={n} forward second: not finished within --budget-s ({e})", flush=True)
            common.emit(dict(bench="bench_design", case="forward second", n=n, aspect=A + DELTA,
                             finished=False, note=str(e)))
            continue
        show(n, "forward second", dict(f2, aspect=A + DELTA))
        if not (j1.converged and j2.converged):
            print(f"N={n}: a packing did not jam; no gradient", flush=True)
            continue
        g1 = gradient(j1, A)
        show(n, "gradient first", g1)
        g2 = gradient(j2, A + DELTA)
        show(n, "gradient second", dict(g2, aspect=A + DELTA))
        ratio = dict(gradient_over_forward_warm=g2["wall_s"] / f2["wall_s"],
                     gradient_over_forward_first=g1["wall_s"] / f1["wall_s"],
                     forward_first_s=f1["wall_s"], forward_second_s=f2["wall_s"],
                     gradient_first_s=g1["wall_s"], gradient_second_s=g2["wall_s"])
        print(f"N={n} gradient / forward: warm {ratio['gradient_over_forward_warm']:.3g}, "
              f"first calls {ratio['gradient_over_forward_first']:.3g}", flush=True)
        common.emit(dict(bench="bench_design", case="ratio", n=n, aspect=A, **ratio))

        if n == 64 and not a.no_vg:
            dj = implicit.DifferentiableJam(fam, [n], setup=setup, key=jax.random.PRNGKey(0))
            vg = jax.value_and_grad(lambda th: dj(th)["phi"])
            for what, theta in (("value_and_grad first", A), ("value_and_grad second", A + DELTA)):
                mark = compiles.mark()
                t0 = time.perf_counter()
                val, g = vg(jnp.asarray(theta))
                val, g = float(jax.block_until_ready(val)), float(g)
                wall = time.perf_counter() - t0
                show(n, what, dict(wall_s=wall, phi=val, dphi_dA=g, steps=dj.last.steps,
                                   aspect=theta, **compiles.since(mark)))


if __name__ == "__main__":
    main()
