"""The job runner: run folders, records, status and signals around a job (capabilities X1–X3).

`run_config` is the library form of ``granjax run``: it validates the config
before anything is written, creates the run folder, records versions / device /
times / status, and marks the record ``interrupted`` on Ctrl-C or SIGTERM and
``failed`` on an exception (re-raised). A job whose results say
``all_at_rest: false`` ends ``not_at_rest`` (its φ and Z are of grains still moving).
``resume=`` re-enters an existing run folder with its own config: a finished run
(``complete`` / ``not_at_rest``) is returned untouched, not recomputed, and a ``--set``
that changes anything but the job's `JobSpec.resume_keys` is refused. Jobs find
their checkpoints with ``run_folder.load_checkpoint(template)`` (X3); the record's
``last_checkpoint`` names the newest checkpoint file that exists. `Progress` is the
progress display a job reports to (a `tqdm` bar on a terminal, a line every 10 s
otherwise); `summary_lines` is what ``granjax run`` prints at the end.

`fault_point` marks the places a run can be cut (tests inject a Ctrl-C, SIGTERM,
SIGKILL or an exception there with ``$GRANJAX_FAULT``; docs/reliability.md).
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
from typing import Any, Iterable, Mapping, TextIO

from granjax.io.config import ConfigError, apply_overrides, from_dict, read_yaml, to_dict
from granjax.io.results import FINISHED, RunFolder, create_run, to_jsonable, utc_now
from granjax.jobs.registry import (JobSpec, allowed_plugins, check_job_name, folder_base, get_job, job_names,
                                   load_plugins)

__all__ = ["EXIT_CODES", "FAULT_ENV", "QUICKSTART_ENV", "InjectedFault", "Progress", "changed_keys",
           "default_config_path", "finished_message", "fault_hits", "fault_point", "read_job_name", "reset_faults", "resolve_config",
           "run_config", "summary_lines"]

QUICKSTART_ENV = "GRANJAX_QUICKSTART"
FAULT_ENV = "GRANJAX_FAULT"

#: Exit codes of ``granjax run`` by outcome (granjax.cli).
EXIT_CODES = {"complete": 0, "failed": 1, "config_error": 2, "not_at_rest": 3, "interrupted": 130}


# --------------------------------------------------------------------------- fault injection


class InjectedFault(RuntimeError):
    """The exception `fault_point` raises for ``$GRANJAX_FAULT=NAME:error``."""


_FAULT_HITS: dict[str, int] = {}


def fault_point(name: str) -> None:
    """A named place where a run can be cut; a no-op unless ``$GRANJAX_FAULT`` names it.

    ``GRANJAX_FAULT=NAME[@K][:ACTION]`` acts at the K-th time (default 1st) this
    process passes ``fault_point(NAME)``: ACTION ``interrupt`` (a Ctrl-C, the default),
    ``sigterm`` or ``sigkill`` (a real signal to this process) or ``error`` (an
    `InjectedFault`). For the fault-injection tests (docs/reliability.md).
    """
    _FAULT_HITS[name] = _FAULT_HITS.get(name, 0) + 1  # counted always: `fault_hits`
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    target, _, action = spec.partition(":")
    target, _, nth = target.partition("@")
    if target != name or _FAULT_HITS[name] != int(nth or 1):
        return
    action = action or "interrupt"
    if action == "interrupt":
        raise KeyboardInterrupt(f"injected at {name}")
    if action == "error":
        raise InjectedFault(f"injected fault at {name}")
    if action in ("sigterm", "sigkill"):
        os.kill(os.getpid(), signal.SIGTERM if action == "sigterm" else signal.SIGKILL)
        time.sleep(5)  # the signal arrives; SIGTERM's handler raises in this frame
        return
    raise ValueError(f"${FAULT_ENV}={spec!r}: action must be interrupt, sigterm, sigkill or error")


def reset_faults() -> None:
    """Forget how often each fault point was passed (tests that run several jobs in one process)."""
    _FAULT_HITS.clear()


def fault_hits() -> dict[str, int]:
    """How often each fault point was passed in this process (since `reset_faults`)."""
    return dict(_FAULT_HITS)


# --------------------------------------------------------------------------- progress


def _duration(seconds: float) -> str:
    """12 s, 3 min 05 s, 2 h 04 min."""
    seconds = max(0.0, float(seconds))
    if seconds < 90:
        return f"{seconds:.0f} s"
    m, s_ = divmod(int(round(seconds)), 60)
    if m < 90:
        return f"{m} min {s_:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min"


class Progress:
    """Progress display on stderr: ``[label]  45.0% 450/1000  eta 15 s  12.3 s  message``.

    On a terminal it is a `tqdm` bar redrawn in place (at most every ``min_interval`` s);
    otherwise (a log file, CI) one line is printed at most every ``log_interval`` s, and
    always for ``done == total``. ``eta`` (seconds) replaces the linear estimate
    ``elapsed × (total − done) / done`` where the job knows better (the packing job: the
    steps to rest, not to the step limit). `stage` prints what the job is doing now
    (building, compiling, measuring). ``enabled=False`` silences it.
    """

    def __init__(self, label: str = "", *, stream: TextIO | None = None, enabled: bool = True,
                 min_interval: float = 0.2, log_interval: float = 10.0):
        self.label, self.enabled = label, enabled
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.min_interval = min_interval
        self.interval = min_interval if self.tty else log_interval
        self.t0 = time.perf_counter()
        self._last = -float("inf")
        self._bar = None
        self.last: tuple[float, float | None, str] | None = None

    def __call__(self, done: float, total: float | None = None, message: str = "", *,
                 eta: float | None = None) -> None:
        self.last = (done, total, message)
        if not self.enabled:
            return
        now = time.perf_counter()
        final = total is not None and done >= total
        if now - self._last < self.interval and not final:
            return
        self._last = now
        el = now - self.t0
        if eta is None and total and 0 < done < total:
            eta = el * (total - done) / done
        if self.tty:
            self._draw(done, total, message, eta, final)
            return
        parts = [f"[{self.label}]" if self.label else ""]
        if total:
            frac = min(max(done / total, 0.0), 1.0)
            parts.append(f"{100 * frac:5.1f}% {done:g}/{total:g}")
        else:
            parts.append(f"{done:g}")
        if eta is not None and not final:
            parts.append(f"eta {_duration(eta)}")
        parts.append(f"{el:.1f} s")
        if message:
            parts.append(message)
        self.stream.write("  ".join(p for p in parts if p) + "\n")
        self.stream.flush()

    def _draw(self, done, total, message, eta, final) -> None:
        from tqdm import tqdm

        if self._bar is None:
            fmt = ("{desc} {percentage:5.1f}%|{bar:24}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]"
                   if total else "{desc} {n_fmt} [{elapsed}{postfix}]")
            self._bar = tqdm(total=total, file=self.stream, desc=f"[{self.label}]" if self.label else "",
                             bar_format=fmt, mininterval=self.min_interval, dynamic_ncols=True,
                             leave=True, disable=False)
        bar = self._bar
        if total is not None and bar.total != total:
            bar.total = total
        bar.n = done
        tail = [f"eta {_duration(eta)}"] if eta is not None and not final else []
        bar.set_postfix_str("  ".join([*tail, message] if message else tail), refresh=False)
        bar.refresh()
        if final:
            self.close()

    def stage(self, message: str) -> None:
        """Print a one-off status line (a new stage of the job: what it builds, compiles, writes)."""
        if self.enabled:
            self.close()
            el = time.perf_counter() - self.t0
            self.stream.write((f"[{self.label}] " if self.label else "") + f"{message}  ({el:.1f} s)\n")
            self.stream.flush()
            self._last = -float("inf")

    def close(self) -> None:
        """End the current bar (the next update starts a new one)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None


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


def read_job_name(path: str | Path, overrides: Iterable[str] = (), *,
                  plugins: Iterable[str] = ()) -> tuple[str, dict, dict]:
    """The first, JAX-free step of `resolve_config`: read the YAML (UTF-8, no duplicate keys),
    apply the ``--set`` overrides, check the ``job:`` name against the known jobs without
    loading any job module.

    Returns (job name, the config data without ``job``, {key path: "--set …"}). Raises
    ConfigError naming the file or the override.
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
        check_job_name(name, tuple(plugins))
    except ConfigError as err:
        raise ConfigError(err.message, key="job", source=src, allowed=err.allowed) from None
    return name, raw, sources


def _key_parts(key: str) -> tuple[str, ...]:
    """``shapes[0].params`` → ("shapes", "0", "params")."""
    return tuple(p for p in key.replace("[", ".").replace("]", "").split(".") if p)


def _override_source(key: str, sources: Mapping[tuple, str]) -> str | None:
    """The ``--set`` that wrote ``key``, a section above it or a key inside it (None: none did)."""
    parts = _key_parts(key)
    hits = [(len(k), s) for k, s in sources.items()
            if k[:len(parts)] == parts or parts[:len(k)] == k]
    return max(hits)[1] if hits and parts else None


def resolve_config(path: str | Path, overrides: Iterable[str] = (), *,
                   plugins: Iterable[str] = ()) -> tuple[str, JobSpec, Any]:
    """Read, override and validate a config (and run its job's check) without running it.

    YAML, the overrides and the job name are checked before any job module (and so JAX)
    is imported (`read_job_name`); then the schema, then the job's own check (which may
    build the shapes). An error caused by a ``--set`` names that override, not the file.
    ``plugins``: opted-in plug-in modules (`granjax.jobs.registry.get_job`).

    Returns (job name, `JobSpec`, validated config). Raises ConfigError.
    """
    path = Path(path)
    name, raw, sources = read_job_name(path, overrides, plugins=plugins)
    src = sources.get(("job",), str(path))
    try:
        spec = get_job(name, plugins=tuple(plugins))
    except ConfigError as err:
        raise ConfigError(err.message, key="job", source=src, allowed=err.allowed) from None
    cfg = from_dict(spec.schema, raw, source=str(path), sources=sources)
    if spec.check is not None:
        try:
            spec.check(cfg, str(path))
        except ConfigError as err:
            over = _override_source(err.key, sources)
            if over is None or err.source != str(path):
                raise
            raise ConfigError(err.message, key=err.key, source=over, allowed=err.allowed) from None
    return name, spec, cfg


def _flat(value: Any, prefix: str = "") -> dict[str, Any]:
    """Dotted keys (``setup.k_n``, ``shapes.0.count``) → leaf values of plain config data."""
    if isinstance(value, Mapping):
        items = [(str(k), v) for k, v in value.items()]
    elif isinstance(value, (list, tuple)):
        items = [(str(i), v) for i, v in enumerate(value)]
    else:
        return {prefix: value}
    out: dict[str, Any] = {}
    for k, v in items:
        out.update(_flat(v, f"{prefix}.{k}" if prefix else k))
    if not items:
        out[prefix] = value
    return out


def changed_keys(old: Any, new: Any) -> list[tuple[str, Any, Any]]:
    """(dotted key, old value, new value) of every leaf that differs between two configs."""
    a, b = _flat(to_dict(old)), _flat(to_dict(new))
    missing = object()
    return [(k, a.get(k, missing), b.get(k, missing)) for k in sorted(set(a) | set(b))
            if a.get(k, missing) != b.get(k, missing)]


def _may_change(key: str, allowed: Iterable[str]) -> bool:
    return any(key == k or key.startswith(k + ".") for k in allowed)


def finished_message(run: RunFolder) -> str:
    """What a ``--resume`` of a finished run says (it recomputes nothing)."""
    return (f"{run.path} is already {run.record.get('status')} (finished {run.record.get('end_time')}); "
            f"nothing was recomputed. To run it again, or with changes: "
            f"granjax run {run.path / 'config.yaml'} [--set KEY=VALUE ...]")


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


def _last_checkpoint(run: RunFolder) -> str | None:
    last = run.latest_checkpoint()
    return None if last is None else last.name


def _resume(run: RunFolder, overrides: list[str], plugins) -> tuple[str, JobSpec, Any]:
    """Checks of a resume, before anything in the folder changes (see `run_config`)."""
    if not (run.path / "record.json").is_file():
        raise ConfigError("not a run folder (no record.json)", source=str(run.path))
    path = run.path / "config.yaml"
    job, spec, stored = resolve_config(path, (), plugins=plugins)
    if run.record.get("status") in FINISHED:
        return job, spec, None
    if not overrides:
        return job, spec, stored
    _, raw_sources = apply_overrides({}, overrides)
    _, _, cfg = resolve_config(path, overrides, plugins=plugins)
    for key, old, new in changed_keys(stored, cfg):
        if not _may_change(key, spec.resume_keys):
            src = _override_source(key, raw_sources) or "--set"
            allowed = ", ".join(spec.resume_keys) or "none"
            raise ConfigError(
                f"a resume continues the stored run, and this changes {key} from {old!r} to {new!r}, "
                f"which its checkpoints and results were not computed with (keys a resume of "
                f"job {job!r} may change: {allowed}). For a run with the new value, start one: "
                f"granjax run {path} {' '.join('--set ' + o for o in overrides)}",
                key=key, source=src)
    return job, spec, cfg


def run_config(config: str | Path | None = None, *, out: str | Path = "runs",
               overrides: Iterable[str] = (), name: str | None = None, resume: str | Path | None = None,
               progress: bool | Progress = True, argv: list[str] | None = None,
               plugins: Iterable[str] = ()) -> RunFolder:
    """Validate a config, create its run folder, run its job, record the outcome.

    Args:
      config: YAML path (default `default_config_path`); ignored with ``resume``.
      out: parent folder of run folders. name: run folder name (default
        ``<job>-<UTC timestamp>``; ``-2``, ``-3`` … appended if taken).
      overrides: ``key.sub=value`` strings (``--set``).
      resume: an existing run folder to continue from its checkpoints. Its config.yaml
        is used; ``overrides`` may change only the job's `JobSpec.resume_keys` (any other
        change is a ConfigError: start a new run instead). A finished run
        (``complete`` / ``not_at_rest``) is returned as it is: nothing recomputed, no
        file changed.
      progress: show a stderr progress display (or a `Progress` to use).
      plugins: plug-in modules to import (their jobs may be named; `PLUGINS_ENV` adds more).

    Returns the `RunFolder`; its record's status is ``complete``, or ``not_at_rest`` when
    the job's results say ``all_at_rest: false``. Raises ConfigError before writing
    anything when the config is invalid; re-raises the job's exception (record
    ``failed``) or KeyboardInterrupt (record ``interrupted``; the exception's
    ``run_folder`` attribute is the run).
    """
    overrides = list(overrides)
    plugins = load_plugins(allowed_plugins(plugins))
    if resume is not None:
        run = RunFolder(resume)
        job, spec, cfg = _resume(run, overrides, plugins)
        if cfg is None:  # finished: left as it is
            if not isinstance(progress, Progress) and progress:
                Progress(job).stage(finished_message(run))
            return run
        run.begin_session()
        if overrides:
            run.write_config(cfg, job=job)
            run.update_record(resume_overrides=[*run.record.get("resume_overrides", []), *overrides])
    else:
        path = Path(config) if config is not None else default_config_path()
        job, spec, cfg = resolve_config(path, overrides, plugins=plugins)
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
        run = create_run(out, name or f"{folder_base(spec)}-{stamp}", config=cfg, job=job,
                         seed=getattr(cfg, "seed", None), seeds=getattr(cfg, "seeds", None), argv=argv)
        run.update_record(config_file=str(path), overrides=overrides)
    prog = progress if isinstance(progress, Progress) else Progress(job, enabled=bool(progress))
    prog.stage(("resuming " if resume is not None else "") + f"run folder {run.path}")
    t0 = time.perf_counter()
    result = None
    try:
        with _sigterm_as_interrupt():
            fault_point("start")
            result = spec.func(cfg, run, prog)
            fault_point("job_done")
            if result is not None:
                run.write_results(to_jsonable(result))
            fault_point("results")
            prog.close()
            status = ("not_at_rest" if isinstance(result, Mapping) and result.get("all_at_rest") is False
                      else "complete")
            run.add_timing("job_s", time.perf_counter() - t0)
            run.update_record(last_checkpoint=_last_checkpoint(run))
            run.set_status(status)
    except KeyboardInterrupt as err:
        err.add_note(f"run folder: {run.path}")
        err.run_folder = run
        prog.close()
        run.add_timing("job_s", time.perf_counter() - t0)
        run.update_record(last_checkpoint=_last_checkpoint(run))
        run.set_status("interrupted", error="SIGTERM" if isinstance(err, _Terminated) else "KeyboardInterrupt")
        raise
    except BaseException as err:
        err.add_note(f"run folder: {run.path}")
        err.run_folder = run
        prog.close()
        run.add_timing("job_s", time.perf_counter() - t0)
        run.update_record(last_checkpoint=_last_checkpoint(run))
        run.set_status("failed", error=traceback.format_exc())
        raise
    return run


def summary_lines(run: RunFolder) -> list[str]:
    """What ``granjax run`` prints when a job ends (the CLI adds the run folder as the last
    line): status and wall time, then the job's own lines (`JobSpec.summary`; the packing
    job: φ ± spread, Z, steps, at rest or not, the pictures), else the results' keys and the
    pictures. File names are relative to the run folder."""
    rec, results = run.record, run.results()
    status, wall = rec.get("status", "?"), rec.get("wall_s")
    head = f"{rec.get('job')}: {status}" + (f" in {_duration(wall)}" if wall is not None else "")
    if rec.get("compile_s"):
        head += f" (compile ≈ {_duration(rec['compile_s'])})"
    if len(rec.get("sessions", [])) > 1:
        head += f", {len(rec['sessions'])} sessions"
    body = None
    try:
        spec = get_job(rec.get("job", ""))
    except ConfigError:
        spec = None
    if spec is not None and spec.summary is not None:
        body = spec.summary(results, run)
    if body is None:
        body = [f"results.json: {', '.join(list(results)[:8])}" + (", …" if len(results) > 8 else "")
                ] if results else []
        pics = sorted(p.name for p in run.plots_dir.glob("*.png")) if run.plots_dir.is_dir() else []
        if pics:
            body.append(f"pictures: plots/ ({', '.join(pics)})")
    return [head] + ["  " + line for line in body]
