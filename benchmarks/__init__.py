"""granjax's benchmarks: one script per measurement, run from the repository root as modules.

    python -m benchmarks.bench_dem --quick
    PYTHONPATH=/path/to/tree python -m benchmarks.bench_dem      # run from /path/to/tree

Library modules (imported by the scripts, never run): `benchmarks.common` (timing with
compile time apart, the machine report, JSON result lines, sub-processes per precision),
`benchmarks.scenarios` (the dense lattice and the walled pile), `benchmarks.yade_scenario`
(the granjax side of the YADE peer scenario). README.md lists the scripts.
"""
