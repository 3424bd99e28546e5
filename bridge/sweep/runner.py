"""``hilbridge sweep``: every combination of a parameter grid, each as an independent run.

A sweep is the Cartesian product of its grid axes (``--grid key=v1,v2,…``) times the seeds
``1..N`` (``--seeds N``), on top of fixed values (``--set key=value``). Each point is a
:class:`RunSpec`; :func:`execute_run` runs it through the same code path as ``hilbridge run``
(:func:`bridge.experiments.run.run_experiment` on the virtual transport) and never raises for a
run that fails: the failure becomes a row with ``status = "failed"`` and its error text.

Engines are existing ones, not home-made: a local
:class:`concurrent.futures.ProcessPoolExecutor` (``--workers N``, default ``os.cpu_count()``)
or a Dask distributed cluster (``--scheduler tcp://HOST:PORT``, ``distributed.Client``), to
which the same function is submitted.

Persistence and resume: each finished run's row and full summary are written at once to
``OUT/runs/<run_id>.json``, where ``run_id`` is the first 16 hex digits of the SHA-256 of the
canonical JSON of (experiment, compensation, parameters, seed, duration). ``--resume`` skips
every run whose file exists; ``results.csv`` (and ``results.parquet`` when pyarrow is
installed) and the plots are rebuilt from those files, in plan order, at the end (also after
an interruption).
"""

from __future__ import annotations

import contextlib
import csv
import difflib
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import sys
import time
import traceback
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing.context import BaseContext
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

from firmware_sim.base import ParamError, Params, ParamValue
from protocols.errors import HilbridgeError

#: Parameters a grid or ``--set`` may not name, and the option to use instead.
RESERVED_KEYS: Mapping[str, str] = {
    "run.seed": "--seeds N (runs seeds 1..N)",
    "pmac.stop_after_s": "--duration SECONDS",
}

#: Numbers every run's row has besides its experiment's metrics (``--metric`` may name them).
RUN_METRICS: tuple[str, ...] = ("run_wall_time_s", "run_cpu_time_s", "wall_time_s", "sim_time_s")

INSTALL_HINT = "pip install hilbridge[sweep]"

Row = dict[str, Any]


#: Most runs one sweep may hold: its table and run list are built up front (memory).
MAX_RUNS = 1_000_000


class SweepError(HilbridgeError, ValueError):
    """A sweep that cannot start: bad grid, unknown key, out-of-range value, missing engine."""


# --------------------------------------------------------------------------- the plan


@dataclass(frozen=True)
class GridAxis:
    """One swept parameter: its key and its values (validated, typed as the parameter's default)."""

    key: str
    values: tuple[ParamValue, ...]


@dataclass(frozen=True)
class SweepSpec:
    """What to sweep.

    ``fixed`` are ``--set`` values applied to every run; ``seeds`` = N runs every grid point
    with seeds 1..N; ``duration_s`` stops every run after that much simulated time (None: the
    whole program); ``record`` writes one MCAP recording per run.
    """

    experiment: str
    grid: tuple[GridAxis, ...]
    compensation: str | None = None
    fixed: tuple[tuple[str, ParamValue], ...] = ()
    seeds: int = 1
    duration_s: float | None = None
    record: bool = False


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep (picklable: it crosses process and machine boundaries)."""

    experiment: str
    compensation: str | None
    params: tuple[tuple[str, ParamValue], ...]
    seed: int
    duration_s: float | None
    record_path: str | None = None

    def identity(self) -> dict[str, Any]:
        """What makes a run the same run (the recording path does not)."""
        return {"experiment": self.experiment, "compensation": self.compensation,
                "params": dict(sorted(self.params)), "seed": self.seed, "duration_s": self.duration_s}

    @property
    def run_id(self) -> str:
        """First 16 hex digits of SHA-256 over the canonical JSON of :meth:`identity`."""
        text = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def label(self) -> str:
        parts = [f"{k}={v}" for k, v in self.params]
        return ", ".join([*parts, f"seed={self.seed}"])


def parse_grid(items: Iterable[str]) -> list[tuple[str, list[str]]]:
    """``key=v1,v2,…`` strings (from ``--grid``) to (key, raw values); refuse anything else clearly."""
    out: list[tuple[str, list[str]]] = []
    seen: set[str] = set()
    for item in items:
        key, sep, rhs = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise SweepError(f"--grid expects key=v1,v2,…, got {item!r} (e.g. --grid pmac.loop_hz=376,752,1504)")
        values = [v.strip() for v in rhs.split(",")]
        if any(v == "" for v in values):
            raise SweepError(f"--grid {key}: empty value in {rhs!r} (values are separated by single commas)")
        if key in seen:
            raise SweepError(f"--grid {key} is given twice: put all its values in one --grid")
        seen.add(key)
        out.append((key, values))
    return out


def make_spec(
    experiment: str,
    grid: Sequence[tuple[str, Sequence[ParamValue]]],
    *,
    compensation: str | None = None,
    fixed: Mapping[str, ParamValue] | None = None,
    seeds: int = 1,
    duration_s: float | None = None,
    record: bool = False,
) -> SweepSpec:
    """A validated :class:`SweepSpec`: every key known, every value in its range, no clashes.

    Values are coerced to the parameter's type (``"752"`` -> 752.0 for a float parameter), so
    two spellings of one value are one run.
    """
    from bridge.experiments.registry import EXPERIMENTS, Compensation

    if experiment not in EXPERIMENTS:
        raise SweepError(f"unknown experiment {experiment!r} (known: {', '.join(sorted(EXPERIMENTS))})")
    if not grid:
        raise SweepError("a sweep needs at least one --grid key=v1,v2,…")
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise SweepError(f"--seeds must be an integer >= 1 (runs seeds 1..N), got {seeds!r}")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise SweepError(f"--duration must be > 0 s, got {duration_s}")
    if compensation is not None:
        try:
            compensation = Compensation(compensation).value
        except ValueError:
            raise SweepError(f"--compensation {compensation!r} is not one of "
                             f"{', '.join(c.value for c in Compensation)}") from None
    probe = Params(EXPERIMENTS[experiment].spec.declarations())
    fixed = dict(fixed or {})
    grid_keys = [k for k, _ in grid]
    for key in [*grid_keys, *fixed]:
        if key in RESERVED_KEYS:
            raise SweepError(f"{key} cannot be swept or set here: use {RESERVED_KEYS[key]}")
    for key in grid_keys:
        if key in fixed:
            raise SweepError(f"{key} is both swept (--grid) and fixed (--set): keep one")
    if compensation is not None and "pmac.compensation" in [*grid_keys, *fixed]:
        raise SweepError("pmac.compensation is given twice: use --compensation or --grid/--set, not both")
    axes = []
    for key, raw in grid:
        typed = tuple(_validate(probe, key, v, "--grid") for v in raw)
        dupes = sorted({str(v) for v in typed if typed.count(v) > 1})
        if dupes:
            raise SweepError(f"--grid {key} lists {', '.join(dupes)} more than once")
        axes.append(GridAxis(key, typed))
    typed_fixed = tuple((k, _validate(probe, k, v, "--set")) for k, v in fixed.items())
    runs = math.prod(len(a.values) for a in axes) * seeds
    if runs > MAX_RUNS:
        raise SweepError(f"this sweep is {runs:,} runs ({' x '.join(str(len(a.values)) for a in axes)} grid points "
                         f"x {seeds:,} seeds); a sweep holds at most {MAX_RUNS:,}: split it into several --out "
                         "directories")
    return SweepSpec(experiment, tuple(axes), compensation, typed_fixed, seeds, duration_s, record)


def check_metrics(experiment: str, metrics: Sequence[str] | None) -> tuple[str, ...]:
    """The metrics to plot: ``metrics`` if every one is a number of the experiment's summary (or
    of every run's row, :data:`RUN_METRICS`), else SweepError naming the nearest; the
    experiment's default metrics when none are given."""
    from bridge.experiments.registry import EXPERIMENTS

    exp = EXPERIMENTS[experiment]
    if not metrics:
        return exp.default_metrics
    known = [*(m.key for m in exp.metrics), *RUN_METRICS]
    for metric in metrics:
        if metric not in known:
            near = difflib.get_close_matches(metric, known, n=3, cutoff=0.5)
            hint = f"; did you mean {' or '.join(near)}?" if near else ""
            raise SweepError(f"--metric {metric!r} is not a number of a {experiment} summary{hint} "
                             f"(known: {', '.join(known)})")
    return tuple(metrics)


def _validate(probe: Params, key: str, value: ParamValue, option: str) -> ParamValue:
    try:
        probe.set(key, value)
    except ParamError as exc:
        raise SweepError(f"{option} {key}={value}: {exc}") from None
    return probe[key]


def plan_sweep(spec: SweepSpec, out_dir: Path | None = None) -> list[RunSpec]:
    """Every run of ``spec`` in grid order (last axis fastest, seeds innermost).

    Each combination is built into a rig with :func:`bridge.experiments.registry.experiment_rig` before
    anything runs, so a combination the rig refuses (e.g. an invalid harness) stops the sweep
    up front with the point and the reason. ``out_dir`` places recordings when ``spec.record``.
    """
    from bridge.experiments.registry import experiment_rig

    runs: list[RunSpec] = []
    for combo in itertools.product(*(axis.values for axis in spec.grid)):
        params = (*zip((a.key for a in spec.grid), combo, strict=True), *spec.fixed)
        try:
            experiment_rig(spec.experiment, compensation=spec.compensation, values=dict(params),
                           seed=1, duration_s=spec.duration_s)
        except (ParamError, ValueError) as exc:
            point = ", ".join(f"{k}={v}" for k, v in params)
            raise SweepError(f"grid point {point}: {exc}") from None
        for seed in range(1, spec.seeds + 1):
            run = RunSpec(spec.experiment, spec.compensation, tuple(params), seed, spec.duration_s)
            if spec.record and out_dir is not None:
                run = RunSpec(run.experiment, run.compensation, run.params, seed, run.duration_s,
                              str(Path(out_dir).resolve() / "recordings" / f"{run.run_id}.mcap"))
            runs.append(run)
    return runs


# --------------------------------------------------------------------------- one run


def execute_run(run: RunSpec) -> dict[str, Any]:
    """Run one point exactly as ``hilbridge run`` would, on the virtual transport.

    Returns ``{"row": …, "summary": …, "traceback": …}``: ``row`` is the flat table row
    (parameters, seed, status ``ok``/``failed``, error text, wall and CPU time of the whole
    run in its worker in ``run_wall_time_s`` / ``run_cpu_time_s``, every scalar summary key); ``summary`` is the full summary (None on
    failure). An exception inside the run is caught and reported, never raised.
    """
    from bridge.experiments.run import run_experiment
    from bridge.transports.busmap import Transport

    t0, cpu0 = time.perf_counter(), time.process_time()
    summary: dict[str, Any] | None = None
    error, tb = "", ""
    try:
        record = Path(run.record_path) if run.record_path else None
        if record is not None:
            record.parent.mkdir(parents=True, exist_ok=True)
        summary = run_experiment(run.experiment, compensation=run.compensation, transport=Transport.VIRTUAL,
                                 duration_s=run.duration_s, settings=dict(run.params), seed=run.seed,
                                 show_progress=False, report_dir=None, record=record).summary
    except Exception as exc:
        error = f"{type(exc).__name__}: {exc}"
        tb = traceback.format_exc()
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    row = base_row(run, "ok" if summary is not None else "failed", error, wall, cpu)
    if summary is not None:
        row.update(_json_safe(summary_row(summary, reserved=row)))
        summary = _json_safe(summary)
    return {"row": row, "summary": summary, "traceback": tb}


def base_row(run: RunSpec, status: str, error: str, wall_s: float | None, cpu_s: float | None = None) -> Row:
    """The columns every row has, whether the run succeeded or not (times None if the worker never returned)."""
    row: Row = {"run_id": run.run_id, "status": status, "error": error, "experiment": run.experiment,
                "compensation": run.compensation or "", "seed": run.seed, "duration_s": run.duration_s}
    row.update(dict(run.params))
    row["run_wall_time_s"] = wall_s
    row["run_cpu_time_s"] = cpu_s
    row["summary_path"] = f"runs/{run.run_id}.json"
    row["recording"] = run.record_path or ""
    return row


def summary_row(summary: Mapping[str, Any], *, reserved: Mapping[str, Any]) -> Row:
    """Every scalar of ``summary``; nested mappings flattened to dotted keys, lists joined by ``; ``.

    Keys already in ``reserved`` are kept from there, except ``compensation``, which the
    summary resolves (the experiment's default when the sweep gave none).
    """
    out: Row = {}
    for key, value in _flatten(summary):
        if key in reserved and key != "compensation":
            continue
        out[key] = value
    return out


def _flatten(d: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            yield from _flatten(v, key + ".")
        elif isinstance(v, list | tuple):
            yield key, "; ".join(str(x) for x in v)
        else:
            yield key, v


def _json_safe(obj: Any) -> Any:
    """Plain JSON types (numpy scalars to Python numbers) so rows round-trip through JSON."""
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    item = getattr(obj, "item", None)  # numpy scalar
    if callable(item):
        return _json_safe(item())
    return str(obj)


def failure_result(run: RunSpec, exc: BaseException) -> dict[str, Any]:
    """The result of a run whose worker never returned (died, could not unpickle, was cancelled)."""
    text = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    tb = "".join(traceback.format_exception(exc))
    return {"row": base_row(run, "failed", f"worker: {text}", None), "summary": None, "traceback": tb}


# --------------------------------------------------------------------------- engines


class Engine(Protocol):
    """Runs :func:`execute_run` over runs and yields (run, result) as each one finishes."""

    description: str

    def results(self, runs: Sequence[RunSpec]) -> Iterator[tuple[RunSpec, dict[str, Any]]]: ...

    def __enter__(self) -> Engine: ...

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None: ...


#: Modules a fork server imports once, so that its workers start without importing them.
WORKER_PRELOAD: tuple[str, ...] = ("bridge.sweep.runner", "bridge.experiments.run", "bridge.rig.orchestrate", "bridge.analysis.groove",
                                   "firmware_sim.pmac", "firmware_sim.daq", "firmware_sim.machine")


def _worker_context() -> BaseContext:
    """``forkserver`` where the platform has it (workers fork from a clean single-threaded
    server that has imported :data:`WORKER_PRELOAD`: no inherited threads, sockets or progress
    bars, and no per-worker import time), else ``spawn``."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(list(WORKER_PRELOAD))  # only takes effect before the server starts
        return ctx
    return multiprocessing.get_context("spawn")


class ProcessEngine:
    """A local :class:`~concurrent.futures.ProcessPoolExecutor` of ``workers`` processes
    (started by :func:`_worker_context`). On an error or interrupt in the parent, pending runs
    are cancelled and the pool's own worker processes are terminated.
    """

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise SweepError(f"--workers must be >= 1, got {workers}")
        self.workers = workers
        self.description = f"local process pool, {workers} worker{'s' if workers != 1 else ''}"
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> ProcessEngine:
        self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=_worker_context())
        return self

    def results(self, runs: Sequence[RunSpec]) -> Iterator[tuple[RunSpec, dict[str, Any]]]:
        if self._pool is None:
            raise RuntimeError("use ProcessEngine as a context manager")
        futures: dict[Future[dict[str, Any]], RunSpec] = {self._pool.submit(execute_run, r): r for r in runs}
        for fut in as_completed(futures):
            run = futures[fut]
            try:
                yield run, fut.result()
            except Exception as exc:  # the worker died or the result could not cross back
                yield run, failure_result(run, exc)

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        if exc_type is None:
            pool.shutdown(wait=True)
            return
        procs = list(getattr(pool, "_processes", {}).values())  # this pool's own children
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5)


class DaskEngine:
    """A Dask distributed cluster at ``address`` (``tcp://HOST:PORT``): ``Client.submit`` per run.

    The workers must have hilbridge installed (they import :func:`execute_run`); recordings,
    if any, are written on the worker's file system.
    """

    def __init__(self, address: str, *, connect_timeout_s: float = 20.0, workers_timeout_s: float = 60.0) -> None:
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise SweepError(f"--scheduler needs Dask distributed, which is not installed: {INSTALL_HINT}") from None
        self.address = address
        self.description = f"Dask cluster at {address}"
        self._connect_timeout_s = connect_timeout_s
        self._workers_timeout_s = workers_timeout_s
        self._client: Any = None
        self._futures: list[Any] = []

    def __enter__(self) -> DaskEngine:
        from distributed import Client

        try:
            self._client = Client(self.address, timeout=f"{self._connect_timeout_s}s")
        except (OSError, TimeoutError) as exc:
            raise SweepError(f"cannot reach the Dask scheduler at {self.address}: {exc}") from None
        try:
            self._client.wait_for_workers(1, timeout=self._workers_timeout_s)
        except TimeoutError:
            self._client.close()
            raise SweepError(f"the Dask cluster at {self.address} has no workers "
                             f"(none joined within {self._workers_timeout_s:g} s)") from None
        n = len(self._client.scheduler_info().get("workers", {}))
        self.description = f"Dask cluster at {self.address}, {n} worker{'s' if n != 1 else ''}"
        return self

    def results(self, runs: Sequence[RunSpec]) -> Iterator[tuple[RunSpec, dict[str, Any]]]:
        from distributed import as_completed as dask_as_completed

        tag = uuid.uuid4().hex[:8]
        futures = {self._client.submit(execute_run, r, key=f"hilbridge-run-{r.run_id}-{tag}", pure=False): r
                   for r in runs}
        self._futures = list(futures)
        for fut in dask_as_completed(list(futures)):
            run = futures[fut]
            try:
                yield run, fut.result()
            except Exception as exc:  # KilledWorker, a lost connection, …
                yield run, failure_result(run, exc)

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        client, self._client = self._client, None
        if client is None:
            return
        if exc_type is not None and self._futures:
            with contextlib.suppress(Exception):
                client.cancel(self._futures)
        self._futures = []
        client.close()


# --------------------------------------------------------------------------- the sweep


@dataclass
class SweepResult:
    """What a sweep did and where it wrote it."""

    out_dir: Path
    engine: str
    total: int
    skipped: int
    executed: int
    rows: list[Row] = field(default_factory=list)
    csv_path: Path | None = None
    parquet_path: Path | None = None
    parquet_note: str = ""
    plots: list[Path] = field(default_factory=list)
    interrupted: bool = False
    wall_time_s: float = 0.0

    @property
    def failed(self) -> int:
        return sum(1 for r in self.rows if r.get("status") != "ok")

    @property
    def finished(self) -> int:
        return len(self.rows)


def run_sweep(
    spec: SweepSpec,
    out_dir: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    retry_failed: bool = False,
    plots_dir: Path | None = None,
    metrics: Sequence[str] | None = None,
    progress: bool = True,
    command: str | None = None,
    on_row: Callable[[Row], None] | None = None,
) -> SweepResult:
    """Plan, validate and run every point of ``spec``; write the table and the plots into ``out_dir``.

    ``workers`` sizes the local pool (default ``os.cpu_count()``, at most the runs to do);
    ``scheduler`` (``tcp://HOST:PORT``) uses that Dask cluster instead. Without ``resume`` an
    ``out_dir`` that already holds finished runs of this sweep is refused. With it, those
    runs are skipped (failed ones too, unless ``retry_failed``). A ``KeyboardInterrupt``
    (or one raised by ``on_row``, called after each finished run is saved) stops the sweep:
    the table is still rebuilt from the runs that finished and ``interrupted`` is set.
    """
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    if workers is not None and scheduler is not None:
        raise SweepError("--workers sizes the local pool; with --scheduler the Dask cluster's workers run the sweep")
    if workers is not None and workers < 1:
        raise SweepError(f"--workers must be >= 1, got {workers}")
    metrics = check_metrics(spec.experiment, metrics)
    runs = plan_sweep(spec, out_dir)
    runs_dir = out_dir / "runs"
    done: dict[str, Row] = {}
    for run in runs:
        row = _load_row(runs_dir / f"{run.run_id}.json")
        if row is not None and not (retry_failed and row.get("status") != "ok"):
            done[run.run_id] = row
    if done and not resume:
        raise SweepError(f"{out_dir} already holds {len(done)} finished run(s) of this sweep: pass --resume to "
                         f"skip them (--retry-failed to rerun failed ones), or choose another --out")
    todo = [r for r in runs if r.run_id not in done]
    runs_dir.mkdir(parents=True, exist_ok=True)
    _write_manifest(out_dir, spec, runs, command)
    if scheduler is not None:
        engine: Engine = DaskEngine(scheduler)
    else:
        n = workers if workers is not None else (os.cpu_count() or 1)
        engine = ProcessEngine(max(1, min(n, len(todo))))
    result = SweepResult(out_dir, engine.description, len(runs), len(done), 0)
    bar = _bar(len(runs), len(done), spec.experiment, progress)
    failed_now = sum(1 for r in done.values() if r.get("status") != "ok")
    try:
        if todo:
            with engine:
                result.engine = engine.description
                for run, res in engine.results(todo):
                    res["row"]["summary_path"] = f"runs/{run.run_id}.json"
                    _write_json(runs_dir / f"{run.run_id}.json", {"run": run.identity(), **res})
                    result.executed += 1
                    if res["row"]["status"] != "ok":
                        failed_now += 1
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(failed=failed_now, refresh=False)
                    if on_row is not None:
                        on_row(res["row"])
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        if bar is not None:
            bar.close()
        result.rows = [r for r in (_load_row(runs_dir / f"{run.run_id}.json") for run in runs) if r is not None]
        result.csv_path, result.parquet_path, result.parquet_note = write_tables(out_dir, result.rows)
        axes = [a.key for a in spec.grid if len(a.values) > 1]
        units = _units(spec.experiment)
        result.plots = write_plots(result.rows, axes, plots_dir if plots_dir is not None else out_dir / "plots",
                                   metrics=metrics, units=units)
        result.wall_time_s = time.perf_counter() - t_start
    return result


def _bar(total: int, initial: int, name: str, show: bool) -> Any:
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=f"sweep {name}", unit="run", file=sys.stderr,
                bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} runs [{elapsed}<{remaining}, {rate_fmt}{postfix}]")


def _units(experiment: str) -> dict[str, str]:
    from bridge.experiments.registry import EXPERIMENTS

    return {p.key: p.unit for p in EXPERIMENTS[experiment].spec.declarations()}


def _load_row(path: Path) -> Row | None:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        print(f"hilbridge sweep: ignoring unreadable {path} ({exc}); the run will be redone", file=sys.stderr)
        return None
    row = data.get("row") if isinstance(data, dict) else None
    return row if isinstance(row, dict) else None


def _write_json(path: Path, obj: Any) -> None:
    """Write atomically: a reader (or a resumed sweep) never sees half a file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=True) + "\n")
    os.replace(tmp, path)


def _write_manifest(out_dir: Path, spec: SweepSpec, runs: Sequence[RunSpec], command: str | None) -> None:
    manifest = {
        "experiment": spec.experiment,
        "compensation": spec.compensation,
        "grid": {a.key: list(a.values) for a in spec.grid},
        "fixed": dict(spec.fixed),
        "seeds": spec.seeds,
        "duration_s": spec.duration_s,
        "record": spec.record,
        "command": command,
        "runs": [r.run_id for r in runs],
    }
    _write_json(out_dir / "sweep.json", manifest)


# --------------------------------------------------------------------------- tables


def columns_of(rows: Sequence[Row]) -> list[str]:
    """Every key of every row, in first-seen order (the sweep columns come first in each row)."""
    cols: dict[str, None] = {}
    for r in rows:
        for k in r:
            cols.setdefault(k, None)
    return list(cols)


def write_tables(out_dir: Path, rows: Sequence[Row]) -> tuple[Path, Path | None, str]:
    """``results.csv`` always; ``results.parquet`` when pyarrow is installed (else a note why not)."""
    cols = columns_of(rows)
    csv_path = out_dir / "results.csv"
    tmp = csv_path.with_name(".results.csv.tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, restval="", extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    os.replace(tmp, csv_path)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return csv_path, None, f"results.parquet not written: pyarrow is not installed ({INSTALL_HINT})"
    arrays = {c: _arrow_column(pa, [r.get(c) for r in rows]) for c in cols}
    pq_path = out_dir / "results.parquet"
    tmp_pq = pq_path.with_name(".results.parquet.tmp")
    pq.write_table(pa.table(arrays), tmp_pq)
    os.replace(tmp_pq, pq_path)
    return csv_path, pq_path, ""


def _arrow_column(pa: Any, values: list[Any]) -> Any:
    """One typed column: bool, int64, float64 or string, whichever every non-missing value fits."""
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return pa.array(values, type=pa.bool_())
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pa.array(values, type=pa.int64())
    if present and all(isinstance(v, int | float) and not isinstance(v, bool) for v in present):
        return pa.array([None if v is None else float(v) for v in values], type=pa.float64())
    return pa.array([None if v is None else str(v) for v in values], type=pa.string())


def read_table(path: Path) -> list[Row]:
    """Rows of a ``results.csv`` with numbers parsed back (empty cells are None)."""
    with Path(path).open(newline="") as fh:
        return [{k: _parse_cell(v) for k, v in r.items()} for r in csv.DictReader(fh)]


def _parse_cell(text: str) -> Any:
    if text == "":
        return None
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


# --------------------------------------------------------------------------- plots


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _finite(v: Any) -> bool:
    return _is_number(v) and math.isfinite(float(v))


#: With 2..this many seeds, plots get one panel per seed instead of averaging over seeds.
MAX_SEED_PANELS = 4


def write_plots(
    rows: Sequence[Row],
    axes: Sequence[str],
    plots_dir: Path,
    *,
    metrics: Sequence[str] | None = None,
    units: Mapping[str, str] | None = None,
) -> list[Path]:
    """One PNG per (metric, swept key): the metric against that key, one line per value of
    the next swept key, every other swept key averaged (mean; shaded band = min..max).

    Seeds are realisations (noise, workpiece form), not a trend: with 2 to
    :data:`MAX_SEED_PANELS` seeds each seed gets its own panel (own y range); with more they
    are averaged too. Only ``ok`` rows count; a metric with no finite value is skipped.
    Numeric keys use a numeric x axis (logarithmic when the values span a factor of 4 or
    more), others are categories in grid order. ``metrics``: the summary keys to plot
    (:func:`run_sweep` passes :func:`check_metrics`'s). Returns the files written.
    """
    ok = [r for r in rows if r.get("status") == "ok"]
    if not ok or not axes:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    units = units or {}
    wanted = list(metrics or ())
    present = [m for m in wanted if any(_finite(r.get(m)) for r in ok)]
    seeds = _ordered(r.get("seed") for r in ok)
    panels: list[Any] = seeds if 1 < len(seeds) <= MAX_SEED_PANELS else [None]
    plots_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    style: dict[str, Any] = {"figure.dpi": 110, "axes.grid": True, "grid.alpha": 0.3, "font.size": 9,
                             "legend.fontsize": 8}
    for metric in present:
        for x_key in axes:
            group = next((k for k in axes if k != x_key), None)
            over = [k for k in axes if k not in (x_key, group)]
            if panels == [None] and len(seeds) > 1:
                over.append(f"{len(seeds)} seeds")
            with plt.rc_context(style):  # type: ignore[arg-type]
                fig, axs = plt.subplots(1, len(panels), figsize=(2.2 + 4.2 * len(panels), 3.8), squeeze=False)
                for ax, seed in zip(axs[0], panels, strict=True):
                    sel = ok if seed is None else [r for r in ok if r.get("seed") == seed]
                    _plot_lines(ax, sel, metric, x_key, group)
                    ax.set_xlabel(_label(x_key, units))
                    ax.set_ylabel(metric)
                    if seed is not None:
                        ax.set_title(f"seed {seed}", fontsize=9)
                if group is not None:
                    axs[0][0].legend(title=_label(group, units), fontsize=8, title_fontsize=8)
                fig.suptitle(f"{metric} vs {x_key}" + (f" (mean over {', '.join(over)}; band min–max)"
                                                       if over else ""), fontsize=9)
                fig.tight_layout()
                path = plots_dir / f"{metric}-vs-{x_key}.png"
                fig.savefig(path)
                plt.close(fig)
            written.append(path)
    return written


def _label(key: str, units: Mapping[str, str]) -> str:
    unit = units.get(key, "")
    return f"{key} [{unit}]" if unit else key


def _ordered(values: Iterable[Any]) -> list[Any]:
    seen: dict[Any, None] = {}
    for v in values:
        seen.setdefault(v, None)
    vals = list(seen)
    return sorted(vals) if all(_is_number(v) for v in vals) else vals


def _plot_lines(ax: Any, rows: Sequence[Row], metric: str, x_key: str, group: str | None) -> None:
    xs = _ordered(r.get(x_key) for r in rows)
    numeric = all(_is_number(v) for v in xs)
    pos = {v: (float(v) if numeric else float(i)) for i, v in enumerate(xs)}
    groups = _ordered(r.get(group) for r in rows) if group is not None else [None]
    for g in groups:
        px, mean, lo, hi = [], [], [], []
        for x in xs:
            vals = [float(r[metric]) for r in rows
                    if r.get(x_key) == x and (group is None or r.get(group) == g) and _finite(r.get(metric))]
            if vals:
                px.append(pos[x])
                mean.append(sum(vals) / len(vals))
                lo.append(min(vals))
                hi.append(max(vals))
        if not px:
            continue
        (line,) = ax.plot(px, mean, marker="o", label=None if g is None else str(g))
        if any(h > low for h, low in zip(hi, lo, strict=True)):
            ax.fill_between(px, lo, hi, color=line.get_color(), alpha=0.15, linewidth=0)
    if numeric:
        vals = [float(v) for v in xs]
        if vals and min(vals) > 0 and max(vals) / min(vals) >= 4:
            ax.set_xscale("log")
            ax.set_xticks(vals)
            ax.set_xticklabels([f"{v:g}" for v in vals])
            ax.minorticks_off()
    else:
        ax.set_xticks(list(pos.values()))
        ax.set_xticklabels([str(v) for v in xs])
