"""The job runner: run folders, records, status and signals around a job (capabilities X1–X3).

`run_config` is the library form of ``granjax run``: it validates the config
before anything is written, creates the run folder, records versions / device /
times / status, and marks the record ``interrupted`` on Ctrl-C or SIGTERM and
``failed`` on an exception (re-raised). ``resume=`` re-enters an existing run
folder with its own config; jobs find their last checkpoint with
``run_folder.load_checkpoint(template)`` (X3). `Progress` is the progress line
a job reports to.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Iterable, TextIO

from granjax.io.config import ConfigError, apply_overrides, from_dict, read_yaml
from granjax.io.results import RunFolder, create_run, to_jsonable, utc_now
from granjax.jobs.registry import JobSpec, folder_base, get_job, job_names

__all__ = ["QUICKSTART_ENV", "Progress", "default_config_path", "resolve_config", "run_config"]

QUICKSTART_ENV = "GRANJAX_QUICKSTART"


# --------------------------------------------------------------------------- progress


class Progress:
    """Progress line on stderr: ``[label] 45% 450/1000  12.3 s  eta 15 s  message``.

    On a terminal the line is redrawn in place (at most every ``min_interval``
    s); otherwise one line is printed at most every ``log_interval`` s. Calling
    with ``done == total`` always prints. ``enabled=False`` silences it.
    """

    def __init__(self, label: str = "", *, stream: TextIO | None = None, enabled: bool = True,
                 min_interval: float = 0.2, log_interval: float = 10.0):
        self.label, self.enabled = label, enabled
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval = min_interval if self.tty else log_interval
        self.t0 = time.perf_counter()
        self._last = -float("inf")
        self._open = False
        self.last: tuple[float, float | None, str] | None = None

    def __call__(self, done: float, total: float | None = None, message: str = "") -> None:
        self.last = (done, total, message)
        if not self.enabled:
            return
        now = time.perf_counter()
        final = total is not None and done >= total
        if now - self._last < self.interval and not final:
            return
        self._last = now
        el = now - self.t0
        parts = [f"[{self.label}]" if self.label else ""]
        if total:
            frac = min(max(done / total, 0.0), 1.0)
            parts.append(f"{100 * frac:5.1f}% {done:g}/{total:g}")
            if 0 < frac < 1:
                parts.append(f"eta {el * (1 - frac) / frac:.0f} s")
        else:
            parts.append(f"{done:g}")
        parts.append(f"{el:.1f} s")
        if message:
            parts.append(message)
        line = "  ".join(p for p in parts if p)
        if self.tty:
            self.stream.write("\r\x1b[2K" + line + ("\n" if final else ""))
            self._open = not final
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def stage(self, message: str) -> None:
        """Print a one-off status line (a new stage of the job)."""
        if self.enabled:
            self.close()
            self.stream.write(f"[{self.label}] {message}\n" if self.label else message + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self._open and self.enabled:
            self.stream.write("\n")
            self.stream.flush()
        self._open = False


# --------------------------------------------------------------------------- running


def default_config_path() -> Path:
    """The config ``granjax run`` uses without arguments.

    In order: the file named by ``$GRANJAX_QUICKSTART``; ``configs/quickstart.yaml``
    under the current directory (running from the repository root, the main
    case); ``configs/quickstart.yaml`` of the checkout this package was imported
    from (editable install). ConfigError lists the places tried if none exists.
    """
    tried = []
    env = os.environ.get(QUICKSTART_ENV)
    if env:
        p = Path(env)
        if p.is_file():
            return p
        raise ConfigError(f"${QUICKSTART_ENV} names a file that does not exist", source=str(p))
    for p in (Path.cwd() / "configs" / "quickstart.yaml",
              Path(__file__).resolve().parents[2] / "configs" / "quickstart.yaml"):
        if p.is_file():
            return p
        tried.append(str(p))
    raise ConfigError("no default config found; pass a config file (tried: " + ", ".join(tried) + ")")


def resolve_config(path: str | Path, overrides: Iterable[str] = ()) -> tuple[str, JobSpec, Any]:
    """Read, override and validate a config (and run its job's check) without running it.

    Returns (job name, `JobSpec`, validated config). Raises ConfigError.
    """
    path = Path(path)
    raw = read_yaml(path)
    raw, sources = apply_overrides(raw, overrides)
    if "job" not in raw:
        raise ConfigError("missing key: every config names its job", key="job", source=str(path),
                          allowed=", ".join(job_names()))
    name = raw.pop("job")
    src = sources.get(("job",), str(path))
    if not isinstance(name, str):
        raise ConfigError(f"job must be a string, got {name!r}", key="job", source=src)
    try:
        spec = get_job(name)
    except ConfigError as err:
        raise ConfigError(err.message, key="job", source=src, allowed=err.allowed) from None
    cfg = from_dict(spec.schema, raw, source=str(path), sources=sources)
    if spec.check is not None:
        spec.check(cfg, str(path))
    return name, spec, cfg


class _Terminated(KeyboardInterrupt):
    """SIGTERM turned into an interrupt so the record is marked like Ctrl-C."""


@contextlib.contextmanager
def _sigterm_as_interrupt():
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise _Terminated("SIGTERM")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def run_config(config: str | Path | None = None, *, out: str | Path = "runs",
               overrides: Iterable[str] = (), name: str | None = None, resume: str | Path | None = None,
               progress: bool | Progress = True, argv: list[str] | None = None) -> RunFolder:
    """Validate a config, create its run folder, run its job, record the outcome.

    Args:
      config: YAML path (default `default_config_path`); ignored with ``resume``.
      out: parent folder of run folders. name: run folder name (default
        ``<job>-<UTC timestamp>``; ``-2``, ``-3`` … appended if taken).
      overrides: ``key.sub=value`` strings (``--set``).
      resume: an existing run folder to continue (its config.yaml is used, with
        ``overrides`` applied on top).
      progress: show a stderr progress line (or a `Progress` to use).

    Returns the `RunFolder`. Raises ConfigError before writing anything when the
    config is invalid; re-raises the job's exception (record ``failed``) or
    KeyboardInterrupt (record ``interrupted``).
    """
    overrides = list(overrides)
    if resume is not None:
        run = RunFolder(resume)
        if not (run.path / "record.json").is_file():
            raise ConfigError("not a run folder (no record.json)", source=str(run.path))
        path = run.path / "config.yaml"
        job, spec, cfg = resolve_config(path, overrides)
        if overrides:
            run.write_config(cfg, job=job)
        run.update_record(resumes=[*run.record.get("resumes", []), utc_now()])
        run.set_status("running")
    else:
        path = Path(config) if config is not None else default_config_path()
        job, spec, cfg = resolve_config(path, overrides)
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
        run = create_run(out, name or f"{folder_base(spec)}-{stamp}", config=cfg,
                         job=job, seed=getattr(cfg, "seed", None), argv=argv)
        run.update_record(config_file=str(path), overrides=overrides)
    prog = progress if isinstance(progress, Progress) else Progress(job, enabled=bool(progress))
    t0 = time.perf_counter()
    try:
        with _sigterm_as_interrupt():
            result = spec.func(cfg, run, prog)
        if result is not None:
            run.write_results(to_jsonable(result))
    except KeyboardInterrupt as err:
        err.add_note(f"run folder: {run.path}")
        prog.close()
        run.add_timing("job_s", time.perf_counter() - t0)
        last = run.latest_checkpoint()
        run.update_record(last_checkpoint=None if last is None else last.name)
        run.set_status("interrupted", error="SIGTERM" if isinstance(err, _Terminated) else "KeyboardInterrupt")
        raise
    except BaseException as err:
        err.add_note(f"run folder: {run.path}")
        prog.close()
        run.add_timing("job_s", time.perf_counter() - t0)
        run.set_status("failed", error=traceback.format_exc())
        raise
    prog.close()
    run.add_timing("job_s", time.perf_counter() - t0)
    run.set_status("complete")
    return run
