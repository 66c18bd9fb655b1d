"""Benchmark of the RobOT matching layer: potentials + matching on lung vessel clouds of 10k to 60k points.

What is measured
----------------
One :meth:`RobotSlicer.Logic.ot.RobotMatching.match` call -- the GeomLoss warm start, the final log-domain Sinkhorn
iterations at ``eps = blur^2`` and the matching ``(v, w)`` -- on float32 CPU torch tensors, balanced OT
(``reach=None``, ``normalize=True``), blur 1 mm, points in mm, for N = M points and each backend of the layer:

- ``tensorized``: dense (row-chunked) torch; run only where N x M <= 1e8 pairs, else "skip (does not fit)";
- ``online``: KeOps reductions, O(N + M) memory;
- ``multiscale``: GeomLoss multiscale warm start, then KeOps;
- ``sparse``: the truncated multiscale Sinkhorn of :mod:`RobotSlicer.Logic.ot.sparse` (scipy, CPU).

and two baselines at the same size:

- ``POT``: ``ot.sinkhorn(method="sinkhorn_log")`` (POT's torch backend, float32) on the dense N x M cost
  ``|x_i - y_j|^2 / 2`` with ``reg = blur^2`` from a cold start, then ``v = P y / P 1 - x`` from the explicit plan.
  The timing includes building the cost and the matching. Run up to 10k points, else "skip".
- ``NN``: :func:`RobotSlicer.Logic.ot.projection.nearest_neighbour_matching` (scipy cKDTree, tree build included).

Data: the shared synthetic lung vessel pair (``<shared>/data/synthetic_vessel_pair``, 30,000 points each, read in mm
by :func:`RobotSlicer.Logic.io.read_synthetic_vessel_pair`; source = moving, target = fixed, point i of one corresponds
to point i of the other). Smaller sizes take one seeded random subset of indices (the same indices in both clouds, so
the correspondence is kept); larger sizes add copies of every point with a seeded Gaussian jitter (``--jitter``,
default 0.5 mm per coordinate, independent in the two clouds; the radius is copied too), then take a seeded subset
if the size is not a multiple of 30,000. These denser clouds have more pairs per point within a few blur: at blur
1 mm the sparse backend's plan holds 23 pairs per point at 30k and 43 at 60k, so its time grows faster than N.
``--growth tile`` instead places translated copies of the pair side by side along x (each shifted by the pair's
extent plus 100 mm): N grows at a fixed sampling density, the pairs per point stay the same (the copies do not
interact), which shows how the time scales with N alone. Masses: ``VesselCloud.masses()`` (proportional to the
vessel radius).

Real pair (``--pairs copd1``): DIR-Lab copd1 as released in PVT1010 (``<shared>/data/copd1_vessels``, 60,000 exhale
particles = moving, 60,000 inhale particles = fixed, radius in mm; read its README), skipped with a message when the
folder is absent. Each size takes a seeded random subset of each cloud (drawn independently: the two trees are not
the same vessels, there is no correspondence), so that 10k, 30k and 60k show how the solver scales on real trees,
whose plan is less sparse than that of the bench clouds (the inhale tree reaches further into the periphery, mass
travels further). Its ``GT err`` is "-"; sizes above 60,000 are skipped.

How
---
Every case (size x method) runs in a fresh Python process (this file with ``--worker``), one after another, so that
its peak memory is its own and a case past ``--timeout`` can be killed. In that process the data are built, then one
warm-up call of the same method on a 256-point subset compiles or loads the KeOps kernels (its time, which includes
any first KeOps compile when the cache is cold, is the ``warm-up s`` column and is *not* in ``time s``), then the
timed call runs. Peak memory: the kernel's resident-set high-water mark is reset just before the timed call
(``/proc/self/clear_refs``) and ``peak +MB`` is ``VmHWM`` after the call minus ``VmRSS`` before it (without
``/proc``: the rise of ``getrusage().ru_maxrss``); ``proc MB`` is the process's ``ru_maxrss`` at the end.

Sinkhorn iterations are capped by ``--max-iter`` (``--peer-max-iter`` for the tensorized, online and multiscale
backends when given: 0 times GeomLoss's own epsilon-scaling, the potentials GeomLoss returns, without the layer's
convergence loop -- the cheapest the peers can be; on these clouds at blur 1 mm they then stop at residuals of
0.1-0.5) and stop at ``--tol`` on the relative L1 marginal violation of the
plan (:func:`RobotSlicer.Logic.ot.matching.marginal_residual`); the table prints the residual reached and whether it met
``tol``, so that the reader sees how converged each timing is. The matchings are compared with a reference: the RobOT
row with the smallest residual at that size.

Device: ``--device cuda`` (any torch device; default ``cpu``) puts the clouds on that device, so that the layer's
``auto`` / ``online`` / ``multiscale`` / ``tensorized`` backends run there (KeOps compiles its CUDA kernels in the
warm-up call); the ``sparse`` backend and the baselines compute on the CPU whatever the device. The timed call ends
with ``torch.cuda.synchronize()`` on a CUDA device, and ``gpu MB`` (peak ``torch.cuda.max_memory_allocated`` of the
timed call) joins the case's record; the machine line names the device and its card.

Threads: unchanged unless ``--threads N`` (sets ``OMP_NUM_THREADS`` and ``torch.set_num_threads`` in every case). On
a small machine whose cores are busy with other work, multithreaded torch and KeOps reductions can stall (seen here:
up to 10x slower and erratic, the multiscale backend worst); ``--threads 1`` then gives steadier numbers, and the
``cpu s`` column (process CPU time of the timed call) leaves out the time spent waiting for a busy core.

Run from the repository root::

    .venv/bin/python bench/robot_matching.py                     # 10k, 30k, 60k: slow on CPU
    .venv/bin/python bench/robot_matching.py --sizes 2000 --max-iter 50
    .venv/bin/python bench/robot_matching.py --backends sparse --baselines nn --threads 1   # bench + real pair
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

#: RobOT backends, in table order.
ROBOT_METHODS = ("tensorized", "online", "multiscale", "sparse")
#: Baselines, in table order.
BASELINES = ("pot", "nn")
#: The tensorized backend and POT are run only up to this many (i, j) pairs.
DENSE_MAX_PAIRS = 100_000_000
#: POT is run only up to this many points per cloud.
POT_MAX_POINTS = 10_000
#: Points per cloud of the warm-up call.
WARMUP_POINTS = 256
#: Clouds of the benchmark, in table order: the bench clouds (shared synthetic pair) and the real copd1 pair.
PAIRS = ("bench", "copd1")
#: Folder of the real pair under ``<shared>/data`` and its moving (exhale) and fixed (inhale) clouds.
REAL_FOLDER = "copd1_vessels"
REAL_FILES = ("copd1_exhale_vessels.vtk", "copd1_inhale_vessels.vtk")
REAL_POINTS = 60_000
TITLES = {"bench": "bench clouds (shared synthetic lung vessel pair, larger sizes as --growth)",
          "copd1": "real pair copd1 (exhale -> inhale, seeded subsets of each tree)"}
LABELS = {"tensorized": "tensorized", "online": "online", "multiscale": "multiscale", "sparse": "sparse",
          "pot": "POT", "nn": "NN"}


# --------------------------------------------------------------------------------------------------------- data
def make_pair(shared: Path, size: int, seed: int, jitter: float, growth: str = "jitter") -> tuple[Any, Any]:
    """Source (moving) and target (fixed) clouds of ``size`` points in mm, point i corresponding to point i; above
    the pair's size, jittered copies of every point (``growth="jitter"``) or translated copies of the pair
    (``"tile"``)."""
    from RobotSlicer.Logic.cloud import VesselCloud
    from RobotSlicer.Logic.io import read_synthetic_vessel_pair

    source, target = read_synthetic_vessel_pair(shared / "data" / "synthetic_vessel_pair")
    rng = np.random.default_rng(seed)
    n = len(source)
    if size <= n:
        index = np.sort(rng.choice(n, size=size, replace=False))
        return source.subset(index), target.subset(index)
    copies = math.ceil(size / n)
    clouds = []
    for cloud in (source, target):
        if growth == "tile":
            extent = np.ptp(np.vstack([source.points, target.points]), axis=0)[0] + 100.0
            points = [cloud.points + [k * extent, 0.0, 0.0] for k in range(copies)]
        else:
            points = [cloud.points] + [cloud.points + rng.normal(0.0, jitter, cloud.points.shape)
                                       for _ in range(1, copies)]
        radius = None if cloud.radius is None else np.tile(cloud.radius, copies)
        clouds.append(VesselCloud(np.concatenate(points), radius=radius))
    if copies * n > size:
        index = np.sort(rng.choice(copies * n, size=size, replace=False))
        clouds = [c.subset(index) for c in clouds]
    return clouds[0], clouds[1]


def make_real_pair(shared: Path, size: int, seed: int) -> tuple[Any, Any]:
    """The real copd1 pair (exhale = moving, inhale = fixed, mm), each cloud reduced to a seeded random subset of
    ``size`` points (independent draws; the whole cloud at or above its size)."""
    from RobotSlicer.Logic import io

    folder = shared / "data" / REAL_FOLDER
    clouds = [io.read_cloud(folder / name, f"copd1 {name}") for name in REAL_FILES]
    rng = np.random.default_rng(seed)
    return tuple(c if size >= len(c) else c.subset(np.sort(rng.choice(len(c), size=size, replace=False)))
                 for c in clouds)


def real_pair_missing(shared: Path) -> str | None:
    """Why the real pair cannot run (a message naming the folder), or None when its files are there."""
    folder = shared / "data" / REAL_FOLDER
    missing = [name for name in REAL_FILES if not (folder / name).is_file()]
    if missing:
        return f"real pair skipped: {', '.join(missing)} not found in {folder} (set ROBOTSLICER_SHARED)"
    return None


def load_pair(args: argparse.Namespace, pair: str, size: int) -> tuple[Any, Any]:
    """Moving and fixed clouds of ``pair`` at ``size`` points (see the module docstring)."""
    if pair == "copd1":
        return make_real_pair(args.shared, size, args.seed)
    return make_pair(args.shared, size, args.seed, args.jitter, args.growth)


# ------------------------------------------------------------------------------------------------------ memory
def _proc_status_kb(key: str) -> int | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _maxrss_kb() -> int:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak // 1024 if sys.platform == "darwin" else peak  # bytes on macOS, kB on Linux


class PeakMemory:
    """Rise of the resident set size (MB) during a ``with`` block: reset high-water mark where Linux allows it."""

    def __enter__(self) -> PeakMemory:
        gc.collect()
        self.reset = False
        try:
            with open("/proc/self/clear_refs", "w") as fh:
                fh.write("5")
            self.reset = True
        except OSError:
            pass
        rss = _proc_status_kb("VmRSS") if self.reset else None
        self.reset = rss is not None
        self.before_kb = rss if rss is not None else _maxrss_kb()
        return self

    def __exit__(self, *exc: object) -> None:
        hwm = _proc_status_kb("VmHWM") if self.reset else None
        after = hwm if hwm is not None else _maxrss_kb()
        self.rise_mb = max(0, after - self.before_kb) / 1024


# ------------------------------------------------------------------------------------------------------ worker
def _tensors(source: Any, target: Any, device: str = "cpu") -> dict[str, Any]:
    import torch

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32, device=device)

    return {"x": t(source.points), "y": t(target.points), "alpha": t(source.masses()), "beta": t(target.masses())}


def _run_robot(method: str, data: dict[str, Any], args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    from RobotSlicer.Logic.ot.matching import RobotMatching

    layer = RobotMatching(blur=args.blur, reach=None, backend=method, normalize=True, tol=args.tol,
                          max_iter=_max_iter(method, args))
    result = layer.match(data["x"], data["y"], alpha=data["alpha"], beta=data["beta"])
    pot = result.potentials
    return result.v, {"iterations": pot.iterations, "residual": pot.residual, "converged": pot.converged,
                      "backend": pot.backend}


def _max_iter(method: str, args: argparse.Namespace) -> int:
    """The cap on the final Sinkhorn iterations of ``method``: ``--peer-max-iter`` for the KeOps and dense backends
    when given (0: GeomLoss's epsilon-scaling alone, as GeomLoss returns its potentials), else ``--max-iter``."""
    return args.max_iter if method == "sparse" or args.peer_max_iter is None else args.peer_max_iter


def _run_pot(data: dict[str, Any], args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    import ot
    import torch

    x, y, a, b = data["x"], data["y"], data["alpha"], data["beta"]
    a, b = a / a.sum(), b / b.sum()
    centre = y.mean(dim=0)
    xc, yc = x - centre, y - centre
    cost = torch.cdist(xc, yc, compute_mode="donot_use_mm_for_euclid_dist").square_().div_(2.0)
    # POT checks the L2 norm of the column-marginal error every 10 iterations: tol / sqrt(M) bounds its L1 by tol.
    plan, info = ot.sinkhorn(a, b, cost, args.blur**2, method="sinkhorn_log", numItermax=args.max_iter,
                             stopThr=args.tol / math.sqrt(y.shape[0]), log=True, warn=False)
    del cost
    rows, cols = plan.sum(dim=1), plan.sum(dim=0)
    residual = max(float((rows.double() - a.double()).abs().sum()), float((cols.double() - b.double()).abs().sum()))
    v = (plan @ y) / rows[:, None] - x
    return v, {"iterations": int(info["niter"]) + 1, "residual": residual, "converged": residual <= args.tol,
               "backend": "pot+torch"}


def _run_nn(data: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    from RobotSlicer.Logic.ot.projection import nearest_neighbour_matching

    v, _ = nearest_neighbour_matching(data["x"], data["y"], alpha=data["alpha"])
    return v, {"backend": "scipy cKDTree"}


def _run_method(method: str, data: dict[str, Any], args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    if method == "pot":
        return _run_pot(data, args)
    if method == "nn":
        return _run_nn(data)
    return _run_robot(method, data, args)


def worker(args: argparse.Namespace) -> int:
    """One case in this (fresh) process: build the data, warm up, time one call, write the result files."""
    import torch

    logging_setup()
    if args.threads:
        torch.set_num_threads(args.threads)
    source, target = load_pair(args, args.worker_pair, args.worker_size)
    cuda = torch.device(args.device).type == "cuda"
    data = _tensors(source, target, args.device)
    small = np.sort(np.random.default_rng(args.seed + 1).choice(min(len(source), len(target)),
                                                                size=min(WARMUP_POINTS, len(source), len(target)),
                                                                replace=False))
    warm_data = _tensors(source.subset(small), target.subset(small), args.device)
    t0 = time.perf_counter()
    _run_method(args.worker_method, warm_data, args)
    warmup_s = time.perf_counter() - t0
    del warm_data

    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    with torch.no_grad(), PeakMemory() as mem:
        t0, c0 = time.perf_counter(), time.process_time()
        v, info = _run_method(args.worker_method, data, args)
        if cuda:
            torch.cuda.synchronize()
        seconds, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    if cuda:
        info["gpu_mb"] = torch.cuda.max_memory_allocated() / 2**20
    v = v.detach().cpu().double().numpy()
    # the real pair has no point-to-point correspondence
    gt_err = (float(np.linalg.norm(source.points + v - target.points, axis=1).mean())
              if args.worker_pair == "bench" else None)
    out = Path(args.worker_out)
    np.save(out.with_suffix(".npy"), v)
    info.update(seconds=seconds, cpu_s=cpu_s, warmup_s=warmup_s, peak_mb=mem.rise_mb, proc_mb=_maxrss_kb() / 1024,
                gt_err_mm=gt_err, threads=torch.get_num_threads(), mean_disp_mm=float(np.linalg.norm(v, axis=1).mean()))
    out.write_text(json.dumps(info))
    return 0


def logging_setup() -> None:
    import logging

    logging.basicConfig(level=logging.ERROR)  # the "not converged" warnings are reported in the table instead


# ------------------------------------------------------------------------------------------------------ parent
@dataclass
class Row:
    size: int
    method: str
    pair: str = "bench"
    status: str = "ok"  # ok | skip (...) | timeout | error
    info: dict[str, Any] = field(default_factory=dict)
    v: np.ndarray | None = None
    error: str = ""


def run_case(pair: str, size: int, method: str, args: argparse.Namespace, tmp: Path) -> Row:
    out = tmp / f"{pair}_{method}_{size}.json"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--worker-pair", pair, "--worker-size", str(size),
           "--worker-method", method, "--worker-out", str(out), "--shared", str(args.shared), "--tol", str(args.tol),
           "--max-iter", str(args.max_iter), "--blur", str(args.blur), "--seed", str(args.seed),
           "--jitter", str(args.jitter), "--growth", args.growth, "--device", args.device]
    if args.peer_max_iter is not None:
        cmd += ["--peer-max-iter", str(args.peer_max_iter)]
    env = os.environ.copy()
    if args.threads:
        cmd += ["--threads", str(args.threads)]
        env.update(OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    print(f"[bench] {pair} N=M={size} {LABELS[method]} ...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout, cwd=REPO_ROOT,
                              env=env)
    except subprocess.TimeoutExpired:
        print(f"[bench]   timeout after {args.timeout:g} s", file=sys.stderr, flush=True)
        return Row(size, method, pair, status="timeout")
    if proc.returncode != 0 or not out.exists():
        tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-5:])
        print(f"[bench]   error (exit {proc.returncode}):\n{tail}", file=sys.stderr, flush=True)
        return Row(size, method, pair, status="error", error=tail)
    info = json.loads(out.read_text())
    print(f"[bench]   {info['seconds']:.2f} s (case wall {time.perf_counter() - t0:.1f} s)", file=sys.stderr,
          flush=True)
    return Row(size, method, pair, info=info, v=np.load(out.with_suffix(".npy")))


def machine_line(threads: str, device: str = "cpu") -> str:
    import torch

    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            names = [line.split(":", 1)[1].strip() for line in fh if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass

    def version(dist: str) -> str:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "n/a"

    return (f"Machine: {cpu or platform.machine()} | {os.cpu_count()} CPUs (threads per case: {threads}) "
            f"| {platform.system()} {platform.release()} | Python {platform.python_version()} "
            f"| torch {torch.__version__} | CUDA available: {torch.cuda.is_available()} | pykeops {version('pykeops')} "
            f"| geomloss {version('geomloss')} | POT {version('POT')} | device used: {_device_name(device)}")


def _device_name(device: str) -> str:
    """``device`` and, for CUDA, the card's name."""
    import torch

    if torch.device(device).type == "cuda" and torch.cuda.is_available():
        return f"{device} ({torch.cuda.get_device_name(torch.device(device))})"
    return device


def _fmt(value: float, spec: str) -> str:
    return format(value, spec)


def table_rows(rows: list[Row]) -> list[list[str]]:
    """Cells of the table, with the timing ratio and the comparison with the reference matching per size."""
    cells = []
    for size in dict.fromkeys(r.size for r in rows):
        group = [r for r in rows if r.size == size]
        robot = [r for r in group if r.method in ROBOT_METHODS and r.status == "ok"]
        fastest = min((r.info["seconds"] for r in robot), default=None)
        ref = min(robot, key=lambda r: r.info["residual"], default=None)
        for r in group:
            label = LABELS[r.method]
            if r.status != "ok":
                cells.append([f"{size:,}", label, r.status] + ["-"] * 11)
                continue
            i = r.info
            if r.method in ROBOT_METHODS:
                label = f"{label} [{i['backend']}]"
            iters = str(i["iterations"]) if "iterations" in i else "-"
            residual = _fmt(i["residual"], ".2e") if "residual" in i else "-"
            conv = ("yes" if i["converged"] else "no") if "converged" in i else "-"
            if ref is None or r is ref:
                rel, mean = ("ref", "ref") if r is ref else ("-", "-")
            else:
                dv = np.linalg.norm(r.v - ref.v, axis=1)
                rel = _fmt(dv.max() / max(np.linalg.norm(ref.v, axis=1).max(), 1e-12), ".2e")
                mean = _fmt(dv.mean(), ".3f")
            ratio = _fmt(i["seconds"] / fastest, ".2f") if fastest else "-"
            cells.append([f"{size:,}", label, _fmt(i["seconds"], ".2f"), _fmt(i["cpu_s"], ".2f"), ratio,
                          _fmt(i["warmup_s"], ".2f"),
                          _fmt(i["peak_mb"], ".0f"), _fmt(i["proc_mb"], ".0f"), iters, residual, conv, rel, mean,
                          "-" if i["gt_err_mm"] is None else _fmt(i["gt_err_mm"], ".2f")])
    return cells


def growth_line(rows: list[Row]) -> str:
    """The time ratio between successive sizes of each method (``growth 10,000 -> 30,000 x2.81, ...``)."""
    parts = []
    for method in dict.fromkeys(r.method for r in rows):
        timed = [r for r in rows if r.method == method and r.status == "ok"]
        steps = [f"{a.size:,} -> {b.size:,} x{b.info['seconds'] / a.info['seconds']:.2f}"
                 for a, b in zip(timed[:-1], timed[1:], strict=True) if a.info["seconds"] > 0]
        if steps:
            parts.append(f"{LABELS[method]}: {', '.join(steps)}")
    return "Growth of the time between sizes: " + ("; ".join(parts) if parts else "-")


HEADER = ["N=M", "method [reduction+warm start]", "time s", "cpu s", "x fastest RobOT", "warm-up s", "peak +MB",
          "proc MB", "iters", "residual", "conv", "max rel |dv|", "mean |dv| mm", "GT err mm"]


def render(cells: list[list[str]]) -> str:
    widths = [max(len(row[k]) for row in [HEADER, *cells]) for k in range(len(HEADER))]
    left = {0, 1}

    def line(row: list[str]) -> str:
        return "| " + " | ".join(c.ljust(w) if k in left else c.rjust(w) for k, (c, w) in
                                 enumerate(zip(row, widths, strict=True))) + " |"

    sep = "|" + "|".join(("-" * (w + 2)) if k in left else ("-" * (w + 1) + ":") for k, w in enumerate(widths)) + "|"
    return "\n".join([line(HEADER), sep, *[line(r) for r in cells]])


def notes(args: argparse.Namespace, rows: list[Row]) -> str:
    text = [
        f"Settings: balanced OT, blur {args.blur:g} mm (eps = {args.blur**2:g} mm^2), float32, tol {args.tol:g}, "
        f"max-iter {args.max_iter}"
        + ("" if args.peer_max_iter is None else f" (tensorized, online, multiscale: {args.peer_max_iter})")
        + f", timeout {args.timeout:g} s per case, seed {args.seed}, jitter {args.jitter:g} mm, "
        f"growth above 30k: {args.growth}.",
        "- time s: one RobotMatching.match call (GeomLoss warm start + final Sinkhorn + matching); POT: cost + "
        "ot.sinkhorn + matching; NN: cKDTree build + query. Kernels are warmed up once per process before timing, "
        f"with the same method on {WARMUP_POINTS} points: 'warm-up s' (includes the first KeOps compile if the cache "
        "was cold) is not in 'time s'. cpu s: the CPU time of that call's process (all its threads): with one thread "
        "it is 'time s' less the time the process waited for a core, the steadier figure on a shared machine.",
        "- x fastest RobOT: time / fastest RobOT backend at that size. peak +MB: rise of the resident set during the "
        "timed call (fresh process per case); proc MB: peak RSS of that whole process.",
        "- iters: final Sinkhorn iterations at eps after the warm start (POT: all iterations, cold start). residual: "
        "relative L1 marginal violation of the plan (RobOT: ot.marginal_residual); conv: residual <= tol.",
        "- max rel |dv| = max_i |v_i - v_ref_i| / max_i |v_ref_i| and mean |dv| = mean_i |v_i - v_ref_i| (mm), where "
        "ref is the RobOT row with the smallest residual at that size. GT err: mean_i |x_i + v_i - y_i| over the "
        "known correspondence of the synthetic pair (none on the real pair: '-').",
    ]
    errors = [r for r in rows if r.status == "error"]
    text += [f"- error N={r.size} {LABELS[r.method]}: {r.error.splitlines()[-1] if r.error else '?'}" for r in errors]
    return "\n".join(text)


def default_shared() -> Path:
    """``$ROBOTSLICER_SHARED``, else ``../shared``; where that holds no ``data/synthetic_vessel_pair``, ``tests/``
    (whose ``data/`` holds the repository's copy of the pair, ``tests/data/README.md``)."""
    env = os.environ.get("ROBOTSLICER_SHARED")
    shared = Path(env) if env else REPO_ROOT.parent / "shared"
    if not (shared / "data" / "synthetic_vessel_pair").is_dir() and (REPO_ROOT / "tests" / "data").is_dir():
        return REPO_ROOT / "tests"
    return shared


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--sizes", default="10000,30000,60000", help="comma-separated N = M")
    parser.add_argument("--backends", default=",".join(ROBOT_METHODS), help="RobOT backends, comma-separated")
    parser.add_argument("--baselines", default=",".join(BASELINES), help="baselines (pot, nn), comma-separated; '' "
                        "for none")
    parser.add_argument("--max-iter", type=int, default=200, help="cap on the final Sinkhorn iterations")
    parser.add_argument("--peer-max-iter", type=int, default=None,
                        help="cap on the final iterations of the tensorized, online and multiscale backends "
                             "(default: --max-iter); 0 times GeomLoss's epsilon-scaling alone, as GeomLoss returns its "
                             "potentials (its residual is in the table)")
    parser.add_argument("--tol", type=float, default=1e-3, help="target marginal residual")
    parser.add_argument("--blur", type=float, default=1.0, help="entropic blur sigma in mm")
    parser.add_argument("--timeout", type=float, default=900.0,
                        help="seconds per case (the whole worker process: data, warm-up and timed call)")
    parser.add_argument("--shared", type=Path, default=default_shared(),
                        help="the shared/ folder ($ROBOTSLICER_SHARED, else ../shared beside the repository)")
    parser.add_argument("--threads", type=int, default=None,
                        help="CPU threads per case (OMP_NUM_THREADS and torch.set_num_threads); None: unchanged")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu",
                        help="torch device of the clouds (cpu, cuda, cuda:1, ...): the layer's dense and KeOps "
                             "backends run there; sparse and the baselines compute on the CPU")
    parser.add_argument("--jitter", type=float, default=0.5, help="std (mm per coordinate) of the duplicates' jitter")
    parser.add_argument("--growth", choices=("jitter", "tile"), default="jitter",
                        help="sizes above the pair's 30k points: jittered duplicates (denser clouds) or translated "
                             "copies of the pair side by side (same density)")
    parser.add_argument("--pairs", default=",".join(PAIRS),
                        help="clouds, comma-separated: bench (the shared synthetic pair, as --growth) and copd1 (the "
                             "real pair, seeded subsets; skipped with a message when its folder is absent)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--worker-pair", default="bench", help=argparse.SUPPRESS)
    parser.add_argument("--worker-size", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--worker-method", help=argparse.SUPPRESS)
    parser.add_argument("--worker-out", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if not args.worker:
        args.sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
        args.backends = [b.strip() for b in args.backends.split(",") if b.strip()]
        args.baselines = [b.strip().lower() for b in args.baselines.split(",") if b.strip()]
        for name in args.backends:
            if name not in ROBOT_METHODS:
                parser.error(f"--backends: unknown backend {name!r}; choose from {ROBOT_METHODS}")
        for name in args.baselines:
            if name not in BASELINES:
                parser.error(f"--baselines: unknown baseline {name!r}; choose from {BASELINES}")
        if not args.sizes or min(args.sizes) < 1:
            parser.error("--sizes: give positive integers")
        args.pairs = [p.strip() for p in args.pairs.split(",") if p.strip()]
        for name in args.pairs:
            if name not in PAIRS:
                parser.error(f"--pairs: unknown pair {name!r}; choose from {PAIRS}")
        import torch

        try:
            device = torch.device(args.device)
        except RuntimeError as exc:
            parser.error(f"--device: {exc}")
        if device.type == "cuda" and not torch.cuda.is_available():
            parser.error(f"--device: {args.device} asked for, but torch sees no CUDA device")
    if "bench" in (args.pairs if not args.worker else [args.worker_pair]) and not (
            args.shared / "data" / "synthetic_vessel_pair").is_dir():
        parser.error(f"--shared: {args.shared}/data/synthetic_vessel_pair not found")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker:
        return worker(args)
    pairs = list(args.pairs)
    skipped = real_pair_missing(args.shared) if "copd1" in pairs else None
    if skipped:
        print(f"[bench] {skipped}", file=sys.stderr, flush=True)
        pairs.remove("copd1")
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="robot_bench_") as tmp:
        for pair in pairs:
            for size in args.sizes:
                for method in [*args.backends, *args.baselines]:
                    if method == "tensorized" and size * size > DENSE_MAX_PAIRS:
                        rows.append(Row(size, method, pair, status="skip (does not fit)"))
                    elif method == "pot" and (size > POT_MAX_POINTS or size * size > DENSE_MAX_PAIRS):
                        rows.append(Row(size, method, pair, status="skip"))
                    elif pair == "copd1" and size > REAL_POINTS:
                        rows.append(Row(size, method, pair, status=f"skip (> {REAL_POINTS // 1000}k)"))
                    else:
                        rows.append(run_case(pair, size, method, args, Path(tmp)))
    used = sorted({str(r.info["threads"]) for r in rows if r.status == "ok"})
    omp = "OMP_NUM_THREADS=" + (str(args.threads) if args.threads else os.environ.get("OMP_NUM_THREADS", "unset"))
    print()
    print(machine_line(f"torch {'/'.join(used) or 'default'}, {omp}", args.device))
    for pair in pairs:
        group = [r for r in rows if r.pair == pair]
        print()
        print(f"RobOT matching benchmark: potentials + matching, {TITLES[pair]} (moving -> fixed), mm")
        print()
        print(render(table_rows(group)))
        print()
        print(growth_line(group))
    print()
    print(notes(args, rows))
    if skipped:
        print(f"- {skipped}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
