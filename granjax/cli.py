"""Command line: ``granjax run [CONFIG] [--out DIR] [--set key=value ...]``, ``granjax list``,
``granjax defaults JOB`` (capabilities X2); the jobs are those of `granjax.jobs`.

``granjax run`` with no config runs ``configs/quickstart.yaml``: the file named
by ``$GRANJAX_QUICKSTART`` if set, else ``configs/quickstart.yaml`` under the
current directory (a user in the repository root, the main case), else the
one in the checkout granjax was installed from (editable install).

Exit codes: 0 complete, 1 the job failed, 2 bad config or arguments,
130 interrupted (Ctrl-C / SIGTERM; the record says ``interrupted`` and the last
checkpoint stays for ``granjax run --resume RUN_DIR``).

``granjax run`` keeps compiled programs in a cache folder on disk and loads them in later
runs (``~/.cache/granjax/jax``; ``GRANJAX_COMPILE_CACHE=0`` turns it off, another value
moves it: `granjax.compile_cache`). The run record's ``device.compile_cache`` names the folder.
"""

from __future__ import annotations

import argparse
import sys

from granjax import enable_compile_cache
from granjax.io.config import ConfigError, describe, dump_config

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="granjax", description="granjax: level-set DEM packing studies.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a config (default: configs/quickstart.yaml)")
    r.add_argument("config", nargs="?", help="YAML config file")
    r.add_argument("--out", default="runs", help="folder for run folders (default: ./runs)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set box.width=64 (repeatable; YAML scalars)")
    r.add_argument("--name", help="run folder name (default: <job>-<UTC time>)")
    r.add_argument("--resume", metavar="RUN_DIR", help="continue an interrupted run from its last checkpoint")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    sub.add_parser("list", help="list the jobs a config can name")
    d = sub.add_parser("defaults", help="print a job's default config as YAML, with its schema")
    d.add_argument("job")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``granjax`` command; returns the exit code."""
    from granjax import jobs

    args = _parser().parse_args(argv)
    try:
        if args.command == "list":
            names = jobs.list_jobs()
            width = max(len(n) for n, _ in names)
            for name, doc in names:
                print(f"{name:{width}s}  {doc}")
            return 0
        if args.command == "defaults":
            spec = jobs.get_job(args.job)
            print(dump_config(spec.schema(), job=args.job), end="")
            print("# schema:\n" + "\n".join("# " + line for line in describe(spec.schema).splitlines()))
            return 0
        if args.resume and args.config:
            raise ConfigError("give either CONFIG or --resume RUN_DIR, not both")
        # compiled programs kept on disk for the next run (granjax.compile_cache; before any compile)
        try:
            enable_compile_cache()
        except ValueError as err:  # a malformed GRANJAX_COMPILE_CACHE_MIN_S
            raise ConfigError(str(err)) from None
        run = jobs.run_config(args.config, out=args.out, overrides=args.overrides, name=args.name,
                              resume=args.resume, progress=not args.quiet,
                              argv=["granjax", *(sys.argv[1:] if argv is None else argv)])
    except ConfigError as err:
        print(f"granjax: config error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        print("granjax: interrupted; the record says so and the last checkpoint is kept "
              f"({'; '.join(getattr(err, '__notes__', []))})", file=sys.stderr)
        return 130
    except Exception as err:  # the record already holds the traceback
        notes = "; ".join(getattr(err, "__notes__", []))
        print(f"granjax: job failed: {type(err).__name__}: {err} ({notes})", file=sys.stderr)
        return 1
    print(run.path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
