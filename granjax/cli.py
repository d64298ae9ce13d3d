"""Command line: ``granjax run [CONFIG] [--out DIR] [--set key=value ...]``, ``granjax list``,
``granjax defaults JOB`` (capabilities X2); the jobs are those of `granjax.jobs`.

``granjax run`` with no config runs ``configs/quickstart.yaml``: the file named
by ``$GRANJAX_QUICKSTART`` if set, else ``configs/quickstart.yaml`` under the
current directory (a user in the repository root, the main case), else the
one in the checkout granjax was installed from (editable install).

It prints what it is doing from the start (the run folder, the shapes being built, the
engine being compiled, then a progress bar of the steps with an estimate of the time to
rest) on stderr, and when the job ends a short summary on stdout (the packing job: φ ± its
spread over seeds, Z, steps, at rest or not, wall time, where the pictures are), whose last
line is the run folder.

Exit codes (`granjax.jobs.EXIT_CODES`):

* 0 complete;
* 1 the job failed (the record holds the traceback);
* 2 bad config or arguments (nothing written), or a ``--resume --set`` that would change
  the stored run;
* 3 ``not_at_rest``: the job ran to its end, but a packing hit ``setup.max_steps`` before
  rest, so its φ and Z are of grains still moving (a warning says which; raise
  ``setup.max_steps``);
* 130 interrupted (Ctrl-C / SIGTERM; the record says ``interrupted`` and names the last
  checkpoint, if one was written, for ``granjax run --resume RUN_DIR``).

``--resume`` of a run that already finished recomputes nothing and exits with the code of
its status. Config errors, ``granjax list`` and ``granjax defaults`` of a bad name are
answered before JAX is imported where the error is in the YAML, an override or the job
name.

``granjax run`` keeps compiled programs in a cache folder on disk and loads them in later
runs (``~/.cache/granjax/jax``; ``GRANJAX_COMPILE_CACHE=0`` turns it off, another value
moves it: `granjax.compile_cache`). The run record's ``device.compile_cache`` names the folder.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from granjax.io.config import ConfigError, describe, dump_config

__all__ = ["main"]

_RUN_EXAMPLES = """examples:
  granjax run                                   the quick start (configs/quickstart.yaml)
  granjax run configs/quickstart.yaml --set setup.max_steps=20000 --set seeds=[0,1]
  granjax run configs/packing_table51.yaml --out runs/t51 --name seeds0-4
  granjax run --resume runs/packing-20250101-120000      continue an interrupted run
  granjax run --plugin mypackage.jobs my_job.yaml        a job of your own (register_job)

exit codes: 0 complete, 1 failed, 2 bad config or arguments, 3 not at rest (a packing hit
setup.max_steps before rest), 130 interrupted (resume with --resume RUN_DIR)."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="granjax", description="granjax: level-set DEM packing studies.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a config (default: configs/quickstart.yaml)",
                       description="Run a config's job in a new run folder, or continue one.",
                       epilog=_RUN_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("config", nargs="?", help="YAML config file")
    r.add_argument("--out", default="runs", help="folder for run folders (default: ./runs)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set setup.max_steps=20000 (repeatable; YAML "
                        "scalars; `granjax defaults JOB` lists the keys)")
    r.add_argument("--name", help="run folder name (default: <job>-<UTC time>)")
    r.add_argument("--resume", metavar="RUN_DIR",
                   help="continue an interrupted run from its checkpoints (a finished one is left as it is)")
    r.add_argument("--plugin", dest="plugins", action="append", default=[], metavar="MODULE",
                   help="import MODULE so that its register_job jobs can be named (repeatable; also "
                        "$GRANJAX_PLUGINS)")
    r.add_argument("--quiet", action="store_true", help="no progress display")
    sub.add_parser("list", help="list the jobs a config can name, with the configs of configs/ that use them")
    d = sub.add_parser("defaults", help="print a job's default config as YAML, with its schema")
    d.add_argument("job")
    return p


def _configs_by_job() -> dict[str, list[str]]:
    """The YAML files of ./configs (or the checkout's) by the job they name (read, not run)."""
    from granjax.io.config import read_yaml
    from granjax.jobs.runner import default_config_path

    try:
        folder = default_config_path().parent
    except ConfigError:
        return {}
    out: dict[str, list[str]] = {}
    for path in sorted(folder.glob("*.yaml")):
        try:
            job = read_yaml(path).get("job")
        except ConfigError:
            continue
        if isinstance(job, str):
            out.setdefault(job, []).append(path.name)
    return out


def _list() -> int:
    from granjax import jobs

    jobs.load_plugins()
    names = jobs.list_jobs()
    configs = _configs_by_job()
    width = max(len(n) for n, _ in names)
    for name, doc in names:
        print(f"{name:{width}s}  {doc}")
        if configs.get(name):
            print(f"{'':{width}s}    configs: {', '.join(configs[name])}")
    others = sorted(set(configs) - {n for n, _ in names})
    for job in others:  # configs naming a plug-in's job (module:attr, or a name it registers)
        print(f"{job:{width}s}  (a plug-in job)  configs: {', '.join(configs[job])}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``granjax`` command; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        if args.command == "list":
            return _list()
        from granjax import jobs

        if args.command == "defaults":
            spec = jobs.get_job(args.job)
            print(dump_config(spec.schema(), job=args.job), end="")
            print("# schema:\n" + "\n".join("# " + line for line in describe(spec.schema).splitlines()))
            return 0
        return _run(args, argv)
    except ConfigError as err:
        print(f"granjax: config error: {err}", file=sys.stderr)
        return jobs_exit("config_error")


def jobs_exit(outcome: str) -> int:
    from granjax.jobs.runner import EXIT_CODES

    return EXIT_CODES[outcome]


def _run(args, argv) -> int:
    from granjax import enable_compile_cache, jobs
    from granjax.jobs.runner import default_config_path, read_job_name

    if args.resume and args.config:
        raise ConfigError("give either CONFIG or --resume RUN_DIR, not both")
    jobs.load_plugins(jobs.registry.allowed_plugins(args.plugins))
    # the YAML, the overrides and the job name: checked before any job module (and JAX) loads
    if args.resume:
        from granjax.io.results import FINISHED, RunFolder
        from granjax.jobs.runner import finished_message

        run_dir = Path(args.resume)
        if not (run_dir / "record.json").is_file():
            raise ConfigError("not a run folder (no record.json)", source=str(run_dir))
        job, _, _ = read_job_name(run_dir / "config.yaml", args.overrides, plugins=args.plugins)
        done = RunFolder(run_dir)
        if done.record.get("status") in FINISHED:  # recompute nothing, change nothing
            print(f"granjax: {finished_message(done)}", file=sys.stderr)
            _print_summary(done)
            return jobs_exit(done.record["status"])
    else:
        job, _, _ = read_job_name(args.config or default_config_path(), args.overrides, plugins=args.plugins)
    if not args.quiet:
        print(f"[{job}] loading JAX and the {job} job …", file=sys.stderr, flush=True)
    # compiled programs kept on disk for the next run (granjax.compile_cache; before any compile)
    try:
        enable_compile_cache()
    except ValueError as err:  # a malformed GRANJAX_COMPILE_CACHE_MIN_S
        raise ConfigError(str(err)) from None
    try:
        run = jobs.run_config(args.config, out=args.out, overrides=args.overrides, name=args.name,
                              resume=args.resume, progress=not args.quiet, plugins=args.plugins,
                              argv=["granjax", *(sys.argv[1:] if argv is None else argv)])
    except KeyboardInterrupt as err:
        run = getattr(err, "run_folder", None)
        last = None if run is None else run.record.get("last_checkpoint")
        where = "" if run is None else f" {run.path}"
        kept = (f"its last checkpoint ({last}) is kept: continue with granjax run --resume{where}"
                if last else "no checkpoint had been written yet: a resume starts the job again"
                + (f" (granjax run --resume{where})" if run is not None else ""))
        print(f"granjax: interrupted; the record says so, and {kept}", file=sys.stderr)
        return jobs_exit("interrupted")
    except ConfigError:
        raise
    except Exception as err:  # the record already holds the traceback
        notes = "; ".join(getattr(err, "__notes__", []))
        print(f"granjax: job failed: {type(err).__name__}: {err} ({notes})", file=sys.stderr)
        return jobs_exit("failed")
    status = run.record.get("status")
    _print_summary(run)
    if status == "not_at_rest":
        print("granjax: warning: not at rest — a packing reached setup.max_steps before rest, so its "
              "φ and Z are of grains still moving (results.json: status not_at_rest); raise "
              "setup.max_steps and run again", file=sys.stderr)
    return jobs_exit(status if status in ("complete", "not_at_rest") else "failed")


def _print_summary(run) -> None:
    from granjax.jobs.runner import summary_lines

    for line in summary_lines(run):
        print(line)
    print(run.path)
    sys.stdout.flush()


if __name__ == "__main__":
    sys.exit(main())
