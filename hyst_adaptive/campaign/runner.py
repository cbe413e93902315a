"""Running a campaign: rows validated, grouped into batches, batches run locally or on a dask
cluster, each finished batch written at once (docs/campaigns.md).

A batch (at most ``batch_size`` rows of one scenario structure) is the unit of work, of
retries and of resume. The process that runs the campaign (the client) writes each batch's rows
as one parquet part file as soon as the batch comes back (to a temporary name, then renamed), so
a killed campaign keeps every finished batch and ``--resume`` runs only the others; a batch
lost with a dask worker is run again by the scheduler on another worker, and its rows are
written once. Workers need only the package (no shared file system).

Executors: ``serial`` (this process; ``--workers 1``, or a campaign of one batch), ``dask`` (an
embedded ``distributed.LocalCluster`` of worker processes, the default: one per local core, at
most one per batch), ``pool`` (``concurrent.futures.ProcessPoolExecutor``), and a running dask
scheduler (``--scheduler tcp://HOST:PORT``). docs/results.md has the measured comparison.
"""
from __future__ import annotations

import datetime as _dt
import errno
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from hyst_adaptive.campaign.engine import run_batch, structure_key
from hyst_adaptive.campaign.results import (CAMPAIGN_FILE, FORMAT_VERSION, PARTS_DIR,
                                            RESULTS_FILE, CampaignError, CampaignWriteError,
                                            combine_parts, part_path, rows_table)
from hyst_adaptive.campaign.spec import CampaignSpec
from hyst_adaptive.core.config import ConfigError, Scenario

__all__ = ["CampaignError", "CampaignWriteError", "Batch", "plan_batches", "run_campaign",
           "run_batch_task", "run_batches_task", "serial_units", "default_workers",
           "EXECUTORS", "SERIAL_MERGE_ROWS", "CAMPAIGN_FILE", "PARTS_DIR",
           "RESULTS_FILE", "FORMAT_VERSION", "part_path", "load_campaign_file", "versions"]

EXECUTORS = ("serial", "dask", "pool")
#: the campaign's own process (serial) runs consecutive batches of one structure together, up to
#: this many rows: the engine's per-sample cost is shared by more runs (docs/results.md)
SERIAL_MERGE_ROWS = 1024
#: connecting to a scheduler gives up after this long [s]
CONNECT_TIMEOUT = 10.0


@dataclass
class Batch:
    id: int
    rows: list          # row indices into spec.rows()
    key: str            # the structure key (engine.structure_key) shared by its rows
    #: the rows' validated scenarios, kept for a run in this process (plan_batches)
    scenarios: list | None = field(default=None, repr=False, compare=False)


def default_workers() -> int:
    """The default ``--workers``: the cores this process may run on (its CPU affinity where the
    system has one, else ``os.cpu_count``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def versions() -> dict:
    import numpy
    import sympy
    import hyst_adaptive
    out = {"hyst_adaptive": hyst_adaptive.__version__, "python": platform.python_version(),
           "numpy": numpy.__version__, "sympy": sympy.__version__}
    for mod in ("pyarrow", "dask", "distributed"):
        try:
            out[mod] = __import__(mod).__version__
        except ImportError:
            out[mod] = None
    return out


def plan_batches(spec: CampaignSpec, progress: Callable | None = None,
                 keep_scenarios: bool = False) -> tuple[list, list]:
    """Every row validated (ConfigError naming the first refused row and field) and the rows
    grouped into batches of one structure, in row order, at most ``spec.batch_size`` each.
    Returns (rows, batches); ``keep_scenarios``: each batch keeps its rows' Scenario objects
    (``Batch.scenarios``) for a run in this process."""
    rows = spec.rows()
    keys: dict[str, str] = {}
    groups: dict[str, list[int]] = {}
    kept: dict[int, Scenario] = {}
    for i, values in enumerate(rows):
        sc = spec.row_scenario(values, i)
        key = structure_key(sc)
        key = keys.setdefault(key, key)
        groups.setdefault(key, []).append(i)
        if keep_scenarios:
            kept[i] = sc
        if progress is not None:
            progress(i + 1, len(rows))
    batches = []
    for key, idx in groups.items():
        # as few batches as batch_size allows, of equal size (+-1): 441 rows at 256 are two
        # batches of 221 and 220, not 256 and 185, so that two workers finish together
        nb = -(-len(idx) // spec.batch_size)
        size, extra = divmod(len(idx), nb)
        a = 0
        for k in range(nb):
            b = a + size + (1 if k < extra else 0)
            batches.append((idx[a], key, idx[a:b]))
            a = b
    batches.sort(key=lambda b: b[0])
    return rows, [Batch(id=k, rows=b[2], key=b[1],
                        scenarios=[kept[i] for i in b[2]] if keep_scenarios else None)
                  for k, b in enumerate(batches)]


def run_batch_task(batch_id: int, row_ids: list, scenarios: list, band: float):
    """The work of one batch: the rows' scenarios (dicts, rebuilt here in a worker; or the
    validated Scenario objects, in the campaign's own process) run by the engine."""
    return run_batches_task([batch_id], [row_ids], scenarios, band)[0]


def run_batches_task(batch_ids: list, row_ids: list, scenarios: list, band: float) -> list:
    """Several batches of one structure run together by the engine (``scenarios``: all their
    rows, in order; ``row_ids``: one list per batch); the result of each, as run_batch_task's.
    A run's row does not depend on the runs beside it, so this only shares the per-sample cost
    (docs/campaigns.md, "Execution")."""
    scs = [sc if isinstance(sc, Scenario) else Scenario.from_dict(sc) for sc in scenarios]
    t0 = time.perf_counter()
    rows = run_batch(scs, band)
    wall = time.perf_counter() - t0
    out, a = [], 0
    for bid, ids in zip(batch_ids, row_ids):
        part = rows[a:a + len(ids)]
        a += len(ids)
        for rid, r in zip(ids, part):
            r["row"] = rid
            r["batch"] = bid
        out.append((bid, part, wall, os.getpid()))
    return out


def serial_units(batches: list, max_rows: int = SERIAL_MERGE_ROWS) -> list:
    """Consecutive batches of one structure grouped into units of at most ``max_rows`` rows (a
    batch larger than that is a unit of its own): what the campaign's own process runs in one
    engine call."""
    units: list = []
    for b in batches:
        last = units[-1] if units else None
        if (last is not None and last[-1].key == b.key
                and sum(len(x.rows) for x in last) + len(b.rows) <= max_rows):
            last.append(b)
        else:
            units.append([b])
    return units


# ----------------------------------------------------------------------------- files
def _write_json(path: Path, doc: dict) -> None:
    tmp = path.with_name("." + path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(doc, indent=1, allow_nan=False, default=_json_default))
        os.replace(tmp, path)
    except OSError as exc:
        _unlink(tmp)
        raise CampaignWriteError(f"cannot write {path}: {exc.strerror or exc}") from None


def _json_default(o):
    try:
        return float(o)
    except (TypeError, ValueError):
        return str(o)


def _unlink(p: Path) -> None:
    try:
        p.unlink()
    except OSError:
        pass


def load_campaign_file(out: Path) -> dict:
    path = Path(out) / CAMPAIGN_FILE
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{out}: not a campaign directory (no {CAMPAIGN_FILE})") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read it: {exc}") from None
    if doc.get("format") != FORMAT_VERSION:
        raise ConfigError(f"{path}: format {doc.get('format')!r}, this version reads "
                          f"{FORMAT_VERSION}")
    return doc


def write_part(out: Path, batch_id: int, axis_names: list, axis_rows: list, rows: list,
               axis_kinds: dict | None = None) -> Path:
    """One batch's rows as a parquet part file, atomically (temporary name, then rename)."""
    import pyarrow.parquet as pq
    path = part_path(out, batch_id)
    tmp = path.with_name("." + path.name + ".tmp")
    table = rows_table(axis_names, axis_rows, rows, axis_kinds)
    try:
        pq.write_table(table, tmp)
        os.replace(tmp, path)
    except OSError as exc:
        _unlink(tmp)
        why = exc.strerror or str(exc)
        if exc.errno == errno.ENOSPC:
            why = "no space left on device"
        raise CampaignWriteError(
            f"cannot write batch {batch_id} to {path}: {why}; the batches already written are "
            f"kept in {out / PARTS_DIR} (run again with --resume once there is room)") from None
    return path


# ----------------------------------------------------------------------------- the run
class _Progress:
    """Batches and runs done, runs/s and the ETA on stderr (a line per ~10 % off a terminal)."""

    def __init__(self, total_runs: int, done_runs: int, stream=None, enabled=True):
        self.stream = stream or sys.stderr
        self.total, self.done, self.start_done = total_runs, done_runs, done_runs
        self.t0 = time.perf_counter()
        self.enabled = enabled
        self._last = -1

    def update(self, runs: int, batches_done: int, batches_total: int):
        self.done += runs
        if not self.enabled:
            return
        tty = getattr(self.stream, "isatty", lambda: False)()
        frac = self.done / max(self.total, 1)
        if not tty and self.done < self.total:
            if int(frac * 10) == self._last:
                return
            self._last = int(frac * 10)
        el = time.perf_counter() - self.t0
        rate = (self.done - self.start_done) / el if el > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        width = 24
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        end = "\n" if self.done >= self.total or not tty else "\r"
        self.stream.write(f"  [{bar}] {self.done}/{self.total} runs ({100 * frac:5.1f} %), "
                          f"batch {batches_done}/{batches_total}, {rate:,.1f} runs/s, "
                          f"eta {eta:6.1f} s{end}")
        self.stream.flush()


def _executor_submit(executor: str, workers: int, scheduler: str | None,
                     connect_timeout: float):
    """(submit(fn, *args) -> future-like, iterate(futures) -> completed, close())."""
    if scheduler is not None or executor == "dask":
        try:
            from distributed import Client, LocalCluster, as_completed
        except ImportError as exc:
            raise CampaignError(f"dask.distributed is not installed ({exc}); install the "
                                f"pinned requirements.txt") from None
        cluster = None
        if scheduler is not None:
            try:
                client = Client(scheduler, timeout=f"{connect_timeout}s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise CampaignError(f"--scheduler {scheduler}: cannot connect to the dask "
                                    f"scheduler there ({type(exc).__name__}: {exc})") from None
        else:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=40)
            client = Client(cluster)

        def submit(fn, *args, key=None):
            return client.submit(fn, *args, key=key, pure=False, retries=2)

        def close():
            client.close()
            if cluster is not None:
                cluster.close()
        return submit, lambda futs: as_completed(futs), close
    if executor == "pool":
        from concurrent.futures import ProcessPoolExecutor, as_completed as cf_completed
        import multiprocessing
        pool = ProcessPoolExecutor(max_workers=workers,
                                   mp_context=multiprocessing.get_context("spawn"))

        def submit(fn, *args, key=None):
            return pool.submit(fn, *args)
        return submit, cf_completed, lambda: pool.shutdown(cancel_futures=True)

    class _Done:
        def __init__(self, fn, args):
            self.fn, self.args = fn, args

        def result(self):
            return self.fn(*self.args)
    return (lambda fn, *args, key=None: _Done(fn, args)), iter, lambda: None


def run_campaign(spec: CampaignSpec, out, workers: int | None = None,
                 scheduler: str | None = None, resume: bool = False,
                 executor: str | None = None, progress: bool = True,
                 connect_timeout: float = CONNECT_TIMEOUT, stream=None,
                 on_batch: Callable | None = None) -> dict:
    """Run every row of ``spec`` into ``out``; returns the campaign.json document.

    ``workers``: local worker processes, default one per local core (``default_workers``) but
    no more than one per SERIAL_MERGE_ROWS runs, and at most one per batch to run; with one, the campaign runs in this process (``serial``) unless
    ``executor`` says otherwise. Every row is validated before anything is written: a refused
    spec leaves ``out`` as it was. campaign.json is written once the executor is up (a
    scheduler that cannot be reached leaves no campaign behind, so the same command can simply
    be run again); a campaign that stops on an error is marked ``failed``.
    ``on_batch(batch_id)`` is called after each part file is written (tests)."""
    stream = stream or sys.stderr
    out = Path(out)
    if workers is None:
        # the local cores, each given at least one engine group's worth of runs: a worker costs
        # a start-up and a design compile, which a smaller campaign does not repay (the
        # 441-run paper grid: 5.6 s in this process, 10.6-12.5 s on two workers, 2026-12-16)
        workers = max(1, min(default_workers(),
                             math.ceil(spec.row_count() / SERIAL_MERGE_ROWS)))
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"--workers: must be an integer >= 1, got {workers!r}")
    if executor is not None and executor not in EXECUTORS:
        raise ConfigError(f"--executor: must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    t_start = time.perf_counter()
    started = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    prior = None
    if (out / CAMPAIGN_FILE).exists():
        if not resume:
            raise ConfigError(f"--out: {out} already holds a campaign ({CAMPAIGN_FILE}); use "
                              f"--resume to finish it, or another directory")
        prior = load_campaign_file(out)
        if prior.get("digest") != spec.digest():
            raise ConfigError(f"--resume: the spec differs from the one {out} was started with "
                              f"(digest {prior.get('digest')} there, {spec.digest()} now); use "
                              f"another directory")
    elif resume and out.exists() and any(out.iterdir()):
        raise ConfigError(f"--resume: {out} holds no {CAMPAIGN_FILE} (not a campaign directory)")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out: {out} exists and is not a directory")
    if progress:
        stream.write(f"campaign {spec.name}: {spec.row_count()} runs; validating every row\n")
    t_val = time.perf_counter()
    # the validated scenarios are kept for a run in this process (no second validation)
    in_process = executor == "serial" or (executor is None and scheduler is None
                                          and workers == 1)
    rows, batches = plan_batches(spec, keep_scenarios=in_process)
    validate_s = time.perf_counter() - t_val
    todo = [b for b in batches if not part_path(out, b.id).exists()]
    if scheduler is None:
        workers = max(1, min(workers, len(todo)))      # no idle worker processes
    if executor is None:
        executor = "serial" if workers == 1 and scheduler is None else "dask"
    axis_names = [a.name for a in spec.axes]
    axis_kinds = {a.name: a.kind for a in spec.axes}
    doc = {"format": FORMAT_VERSION, "name": spec.name, "digest": spec.digest(),
           "spec": spec.to_dict(), "rows": len(rows), "batch_size": spec.batch_size,
           "batches": [{"id": b.id, "rows": b.rows} for b in batches],
           "axes": axis_names, "versions": versions(),
           "executor": "scheduler" if scheduler else executor, "workers": workers,
           "scheduler": scheduler, "status": "running", "started": started,
           "timing": dict((prior or {}).get("timing") or {})}
    doc["timing"]["validate_s"] = validate_s
    done_runs = sum(len(b.rows) for b in batches) - sum(len(b.rows) for b in todo)
    # the executor first: a scheduler that cannot be reached (CampaignError) leaves no
    # directory and no campaign.json behind (and an earlier campaign.json as it was)
    submit, completed, close = (_executor_submit(executor, workers, scheduler,
                                                 connect_timeout) if todo
                                else (None, None, lambda: None))
    batch_walls, pids = [], set()
    wrote_doc = False
    try:
        try:
            (out / PARTS_DIR).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--out: cannot create {out / PARTS_DIR}: {exc.strerror}"
                              ) from None
        _write_json(out / CAMPAIGN_FILE, doc)
        wrote_doc = True
        if progress:
            stream.write(f"  {len(batches)} batches of up to {spec.batch_size} runs"
                         + (f", {len(batches) - len(todo)} already done" if prior else "")
                         + f"; executor {doc['executor']}"
                         + (f" ({workers} workers)" if doc["executor"] != "serial" else "")
                         + "\n")
        bar = _Progress(len(rows), done_runs, stream, progress)
        t_run = time.perf_counter()
        if todo:
            futs = []
            by_id = {b.id: b for b in todo}
            # a worker takes one batch (the unit of retries); this process takes consecutive
            # batches of one structure together, each still written as its own part
            units = serial_units(todo) if executor == "serial" else [[b] for b in todo]
            for unit in units:
                items = []
                for b in unit:
                    items += (b.scenarios if b.scenarios is not None
                              else [spec.scenario_dict(rows[i]) for i in b.rows])
                    b.scenarios = None                # the engine's copy is the only one
                if len(unit) == 1:
                    b = unit[0]
                    futs.append(submit(run_batch_task, b.id, b.rows, items, spec.band,
                                       key=f"{spec.name}-{doc['digest']}-batch-{b.id}"))
                else:
                    futs.append(submit(run_batches_task, [b.id for b in unit],
                                       [b.rows for b in unit], items, spec.band))
            finished = len(batches) - len(todo)
            for fut in completed(futs):
                try:
                    res = fut.result()
                except CampaignError:
                    raise
                except Exception as exc:      # a batch failed in a worker (its traceback)
                    raise CampaignError(f"a batch failed: {type(exc).__name__}: {exc}") from exc
                for bid, brows, wall, pid in (res if isinstance(res, list) else [res]):
                    b = by_id[bid]
                    write_part(out, bid, axis_names, [rows[i] for i in b.rows], brows,
                               axis_kinds)
                    batch_walls.append(wall)
                    pids.add(pid)
                    finished += 1
                    bar.update(len(b.rows), finished, len(batches))
                    if on_batch is not None:
                        on_batch(bid)
        run_s = time.perf_counter() - t_run
        table = combine_parts(out, [b.id for b in batches])
    except BaseException as exc:
        if wrote_doc:
            doc["status"] = "failed"
            doc["error"] = (f"{type(exc).__name__}: {exc}" if not isinstance(
                exc, KeyboardInterrupt) else "interrupted")
            try:
                _write_json(out / CAMPAIGN_FILE, doc)
            except CampaignWriteError:
                pass
        raise
    finally:
        close()
    doc["status"] = "complete"
    doc["finished"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    ran = sum(len(b.rows) for b in todo)
    doc["timing"].update({"run_s": run_s, "total_s": time.perf_counter() - t_start,
                          "runs_this_time": ran,
                          "runs_per_s": ran / run_s if run_s > 0 and ran else None,
                          "batch_wall_s_mean": (sum(batch_walls) / len(batch_walls)
                                                if batch_walls else None),
                          "worker_processes": len(pids)})
    _write_json(out / CAMPAIGN_FILE, doc)
    doc["table"] = table
    return doc
