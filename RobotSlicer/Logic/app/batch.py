"""``robotslicer batch``: many registration jobs from a manifest, resumable, on local processes or a Dask cluster.

The manifest is a csv file with a header: ``id``, ``moving``, ``fixed`` (required) and optional ``moving_landmarks``,
``fixed_landmarks``, ``moving_mask``, ``fixed_mask``, ``dirlab_case``, ``moving_image``, ``fixed_image``,
``warp_image``, ``method``; relative paths are relative to the manifest's folder. Pair ``id`` is registered into
``OUT/id`` by :func:`RobotSlicer.Logic.app.job.run_job`, whose outputs appear all at once (``report.json`` last): a pair
folder with a ``report.json`` is finished and is skipped when the batch runs again, so an interrupted batch resumes
where it stopped. Pairs run in parallel local processes (:class:`concurrent.futures.ProcessPoolExecutor`) or, given
``scheduler``, as tasks of a Dask distributed cluster (``dask.distributed.Client``); the workers must see the input
and output paths (a shared file system).

``OUT/summary.csv`` (rewritten at the end from every pair's report, in manifest order) has one row per pair: status,
method, point counts, the TRE before and after (mm) and the timings of its stages (s).
"""

from __future__ import annotations

import concurrent.futures
import csv
import dataclasses
import io as _io
import json
import multiprocessing
import os
import re
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from ..io import atomic_output
from ..progress import LOGGER, Reporter
from .config import JOB_METHODS, JobConfig
from .job import JobInputs, run_job

PATH_COLUMNS = ("moving", "fixed", "moving_landmarks", "fixed_landmarks", "moving_mask", "fixed_mask",
                "moving_image", "fixed_image", "warp_image")
COLUMNS = ("id", *PATH_COLUMNS, "dirlab_case", "method")
SUMMARY_COLUMNS = ("id", "status", "method", "input_kind", "n_moving", "n_fixed", "n_landmarks",
                   "initial_tre_mean_mm", "tre_mean_mm", "tre_std_mm", "tre_p25_mm", "tre_median_mm", "tre_p75_mm",
                   "tre_max_mm", "time_total_s", "time_extract_s", "time_registration_s", "time_transfer_s", "error")
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass(frozen=True)
class Pair:
    """One manifest row: the pair's ``id`` (its output folder name), its inputs, an optional method override."""

    id: str
    inputs: JobInputs
    method: str | None = None


def read_manifest(path: str | os.PathLike) -> list[Pair]:
    """The pairs of a manifest (module docstring), every path checked to exist before anything runs."""
    manifest = Path(path)
    if not manifest.is_file():
        raise FileNotFoundError(f"manifest: no such file: {manifest}")
    with manifest.open(newline="") as f:
        rows = list(csv.DictReader(f))
        header = tuple(rows[0].keys()) if rows else ()
    if not rows:
        raise InputError(f"manifest: {manifest} has no pairs (expected a header with id, moving, fixed and rows)")
    unknown = [c for c in header if c not in COLUMNS]
    missing = [c for c in ("id", "moving", "fixed") if c not in header]
    if unknown or missing:
        raise InputError(f"manifest: columns {missing or ''} missing, {unknown or ''} unknown; expected {COLUMNS}")
    pairs, seen = [], set()
    for line, row in enumerate(rows, start=2):
        pair_id = (row["id"] or "").strip()
        if not _ID.match(pair_id) or pair_id in seen:
            raise InputError(f"manifest: line {line}: id {pair_id!r} is empty, repeated or not a plain folder name")
        seen.add(pair_id)
        paths = {}
        for column in PATH_COLUMNS:
            value = (row.get(column) or "").strip()
            if value:
                p = Path(value) if Path(value).is_absolute() else manifest.parent / value
                if not p.exists():
                    raise FileNotFoundError(f"manifest: line {line} ({pair_id}): {column} {p} does not exist")
                paths[column] = p
        for column in ("moving", "fixed"):
            if column not in paths:
                raise InputError(f"manifest: line {line} ({pair_id}): {column} is empty")
        method = (row.get("method") or "").strip() or None
        if method is not None and method not in JOB_METHODS:
            raise InputError(f"manifest: line {line} ({pair_id}): method {method!r} is not one of {JOB_METHODS}")
        pairs.append(Pair(pair_id, JobInputs(dirlab_case=(row.get("dirlab_case") or "").strip() or None, **paths),
                          method))
    return pairs


def summary_row(pair_id: str, report: dict | None, error: str = "") -> dict:
    """One row of ``summary.csv`` from a pair's report (None: the pair failed with ``error``)."""
    row = dict.fromkeys(SUMMARY_COLUMNS, "")
    row["id"] = pair_id
    if report is None:
        row.update(status="failed", error=error)
        return row
    timings = report.get("timings_s", {})
    row.update(status="done", method=report["method"], input_kind=report.get("input_kind", ""),
               n_moving=report["n_moving"], n_fixed=report["n_fixed"], n_landmarks=report.get("n_landmarks", ""),
               time_total_s=timings.get("total", ""), time_registration_s=timings.get("registration", ""),
               time_transfer_s=timings.get("transfer", ""),
               time_extract_s=round(sum(v for k, v in timings.items() if k.startswith("extract")), 3) or "")
    if "tre_mm" in report:
        row["initial_tre_mean_mm"] = report["initial_tre_mm"]["mean"]
        for key in ("mean", "std", "p25", "median", "p75", "max"):
            row[f"tre_{key}_mm"] = report["tre_mm"][key]
    return row


def _finished(out: Path) -> dict | None:
    report = out / "report.json"
    return json.loads(report.read_text()) if report.is_file() else None


def run_pair(pair: Pair, config: JobConfig, out_root: Path, threads: int | None = None) -> dict:
    """Register ``pair`` into ``out_root / pair.id`` unless it is finished; its summary row. Bad input of one pair
    fails that pair (its row says why), not the batch. Runs in a worker process."""
    if threads:
        import torch

        torch.set_num_threads(threads)
    out = Path(out_root) / pair.id
    if (report := _finished(out)) is not None:
        return summary_row(pair.id, report)
    if pair.method is not None:
        config = dataclasses.replace(config, method=pair.method)
    try:
        return summary_row(pair.id, run_job(pair.inputs, config, out))
    except (ValueError, OSError) as exc:
        return summary_row(pair.id, None, str(exc).splitlines()[0] if str(exc) else type(exc).__name__)


def _local(todo: list[Pair], config: JobConfig, out: Path, workers: int | None):
    """Yield the summary rows of ``todo`` as local worker processes finish them."""
    cpus = os.cpu_count() or 1
    workers = workers or max(1, min(len(todo), cpus // 2))
    threads = max(1, cpus // workers)
    context = multiprocessing.get_context("spawn")  # torch and KeOps state must not be forked
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = [pool.submit(run_pair, pair, config, out, threads) for pair in todo]
        try:
            for future in concurrent.futures.as_completed(futures):
                yield future.result()
        except BaseException:
            for future in futures:
                future.cancel()
            raise


def _dask(todo: list[Pair], config: JobConfig, out: Path, scheduler: str):
    """Yield the summary rows of ``todo`` as the Dask cluster at ``scheduler`` finishes them."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError:  # pragma: no cover - distributed is a declared dependency
        raise InputError("--scheduler: needs the 'distributed' package (pip install 'dask[distributed]')") from None
    try:
        client = Client(scheduler, timeout="20s")
    except (OSError, TimeoutError) as exc:
        raise InputError(f"--scheduler: cannot reach a Dask scheduler at {scheduler}: {exc}") from None
    with client:
        futures = [client.submit(run_pair, pair, config, out, key=f"robotslicer-{pair.id}-{os.getpid()}",
                                 pure=False) for pair in todo]
        try:
            for future in as_completed(futures):
                yield future.result()
        except BaseException:
            client.cancel(futures)
            raise


def run_batch(pairs: list[Pair], config: JobConfig, out: str | os.PathLike, *, scheduler: str | None = None,
              workers: int | None = None, reporter: Reporter | None = None) -> dict:
    """Register every unfinished pair and write ``out/summary.csv``; return ``{"summary", "pairs"}``."""
    reporter = reporter or Reporter(bars=False)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out: {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    rows = {pair.id: summary_row(pair.id, report) for pair in pairs if (report := _finished(out / pair.id))}
    todo = [pair for pair in pairs if pair.id not in rows]
    LOGGER.info(f"batch: {len(pairs)} pairs, {len(rows)} finished already, {len(todo)} to run")
    with reporter.stage("batch", total=len(pairs)) as stage:
        stage.advance(len(rows))
        if todo:
            results = _dask(todo, config, out, scheduler) if scheduler else _local(todo, config, out, workers)
            for row in results:
                rows[row["id"]] = row
                stage.message(f"{row['id']} {row['status']}")
                stage.advance()
    ordered = [rows[pair.id] for pair in pairs]
    text = _io.StringIO()
    writer = csv.DictWriter(text, fieldnames=SUMMARY_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(ordered)
    with atomic_output(out / "summary.csv") as tmp:
        tmp.write_text(text.getvalue())
    return {"summary": str(out / "summary.csv"), "pairs": ordered}
