"""D-RobOT ablation (paper Tab. ``ablation``): pre-alignment, network, post-processing, deformation model.

Datasets (``--datasets``):

- ``heldout``: ``--pairs`` synthetic pairs of :func:`RobotSlicer.Logic.drobot.data.make_pair` with seeds that no
  training run draws (validation seed base + 1000 + k, grown or shared-tree bases as in training), *without* the
  training's pre-alignment stand-in, ``--points`` points per cloud; 300 seeded moving points as landmarks, their
  ground-truth positions as the fixed landmarks;
- ``heldout-ct``: as ``heldout``, every pair particles extracted from a synthetic CT pair (``ct`` pairs of
  :func:`~RobotSlicer.Logic.drobot.data.make_pair`: exhale and inhale CTs of 256 x 256 x 121 voxels extracted
  independently, the ground truth through the pair's known motion), seeds that no training run draws;
- ``shared-pair``: the shared synthetic vessel pair (30k points, point i <-> point i), the 300 seeded landmarks
  of ``bench/real_lung.py`` (seed 0);
- ``copd1``: the real DIR-Lab copd1 pair (``data/copd1_vessels``, 300 expert landmarks, read by
  ``bench/real_lung.py``; evaluation only: nothing is chosen from it).

Rows, for each dataset, all with the ``lung`` preset's registration options and the shipped weights:
``affine`` (the D-RobOT pre-alignment alone), ``affine + post`` (pre-alignment and the two post-processing
passes, no network: what the network adds is the difference to the ``drobot-* refine=null`` rows), ``net spline``
without pre-alignment, ``affine + net {raw, spline, lddmm}`` without step 3, the three ``drobot-*`` methods with
``drobot.refine = null`` (pre-alignment, network, post-processing x 2: the paper's D-RobOT), ``density`` (the
product's method: pre-alignment, density fit, its corrections), the three ``drobot-*`` methods as
``robotslicer register`` runs them (``drobot.refine = "density"``: pre-alignment, network, the density refinement
of the network's map; what the network adds to ``density`` is the difference to that row), and ``srobot-spline``
(``--no-srobot`` skips it; ``--rows network`` keeps only ``affine`` and the rows that read the weights, to compare
two weights records; ``--rows paper`` those without the density refinement; ``--passes K`` runs the network in
``K`` passes, ``drobot.network_passes``). One pre-alignment per pair is shared by the ``affine*`` rows; each row's
time adds the pre-alignment's. Columns: mean / median / p75 / p95 TRE (mm; held-out: averaged per pair, then over
pairs, and pooled percentiles) and the time per pair (s, this machine).

Run from the repository root, one thread::

    ROBOTSLICER_SHARED=../shared .venv/bin/python bench/drobot.py --threads 1
        [--datasets heldout,heldout-ct,shared-pair,copd1] [--pairs 3] [--points 20000] [--json out.json]
        [--weights other_record.json] [--rows network|paper] [--passes K]
    ROBOTSLICER_SHARED=../shared .venv/bin/python bench/drobot.py --threads 1 --probe 6 [--weights ...]

``--probe N`` prints only :func:`probe`: what the network reads from the fixed cloud, on N validation pairs.
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__":
    for i, arg in enumerate(sys.argv):
        if arg == "--threads" and i + 1 < len(sys.argv):
            for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ[name] = sys.argv[i + 1]

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from RobotSlicer.Logic.app.config import build_config  # noqa: E402
from RobotSlicer.Logic.cloud import VesselCloud  # noqa: E402
from RobotSlicer.Logic.drobot.data import VALIDATION_SEED_BASE, DataConfig, make_pair, shared_source_tree  # noqa: E402
from RobotSlicer.Logic.drobot.inference import drobot_deform  # noqa: E402
from RobotSlicer.Logic.registration.pipeline import RegistrationOptions, Run, prealign_affine, register  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from real_lung import load_copd1, load_shared_pair  # noqa: E402

DATASETS = ("heldout", "heldout-ct", "shared-pair", "copd1")
#: Held-out pairs start here: beyond every validation pair a training run uses.
HELDOUT_OFFSET = 1000


def heldout_cases(shared: Path, n_pairs: int, n_points: int, ct: bool = False) -> list[tuple]:
    tree = None if ct else shared_source_tree(shared)
    cfg = DataConfig(n_points=n_points, base_points=max(16_000, int(1.3 * n_points)), prealign=False,
                     ct_fraction=1.0 if ct else 0.0)
    cases = []
    for k in range(n_pairs):
        seed = VALIDATION_SEED_BASE + HELDOUT_OFFSET + k
        pair = make_pair(seed, cfg, tree)
        idx = np.sort(np.random.default_rng(k).choice(n_points, size=300, replace=False))
        cases.append((f"heldout {seed} ({pair.kind})", VesselCloud(pair.moving, radius=pair.moving_radius),
                      VesselCloud(pair.fixed, radius=pair.fixed_radius), pair.moving[idx],
                      pair.moving[idx] + pair.flow[idx]))
    return cases


def shared_case(shared: Path) -> tuple:
    case = load_shared_pair(shared, seed=0, n_landmarks=300)
    return (case.name, case.moving, case.fixed, case.landmarks_moving, case.landmarks_fixed)


def copd1_case(shared: Path) -> tuple:
    case = load_copd1(shared)
    return (case.name, case.moving, case.fixed, case.landmarks_moving, case.landmarks_fixed)


def _timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def ablation(case: tuple, options: RegistrationOptions, srobot: bool, every_row: bool = True,
             refined: bool = True) -> list[dict]:
    """Every row of the module docstring on one case (``every_row=False``: ``affine`` and the rows that read the
    weights; ``refined=False``: without the ``refine="density"`` rows): ``{"row", "errors" (per landmark, mm),
    "seconds"}``."""
    name, moving, fixed, lm_m, lm_f = case
    rows = []

    def add(row: str, transform, seconds: float) -> None:
        warped = transform.transform_points(np.asarray(lm_m, dtype=np.float64))
        rows.append({"row": row, "errors": np.linalg.norm(warped - lm_f, axis=1), "seconds": seconds})
        print(f"  {name}: {row}: {rows[-1]['errors'].mean():.2f} mm, {seconds:.1f} s", flush=True)

    run = Run(moving, fixed, dataclasses.replace(options), None)
    prealign, t_pre = _timed(lambda: prealign_affine(run, moving, fixed, options.blur))
    add("affine", prealign, t_pre)
    if every_row:
        post, t = _timed(lambda: run.smooth(prealign, 2, options.post_centres, sampled=True))
        add("affine + post", post, t_pre + t)
    deep, t = _timed(lambda: drobot_deform(run, None, moving, fixed, "spline", post=False))
    add("net spline (no affine)", deep, t)
    for model in ("raw", "spline", "lddmm"):
        deep, t = _timed(lambda model=model: drobot_deform(run, prealign, moving, fixed, model, post=False))
        add(f"affine + net {model}", deep, t_pre + t)
    def drobot_rows(refine: str | None) -> None:
        run_options = dataclasses.replace(options, drobot=dataclasses.replace(options.drobot, refine=refine))
        for model in ("raw", "spline", "lddmm"):
            result = register(moving, fixed, f"drobot-{model}", run_options)
            add(f"drobot-{model} refine={refine or 'null'}", result.transform, result.timings_s["total"])

    drobot_rows(None)
    if every_row:
        result = register(moving, fixed, "density", options)
        add("density", result.transform, result.timings_s["total"])
    if refined:
        drobot_rows("density")
    if srobot and every_row:
        result = register(moving, fixed, "srobot-spline", options)
        add("srobot-spline", result.transform, result.timings_s["total"])
    return rows


def table(title: str, per_case: list[list[dict]]) -> str:
    lines = [f"### {title}", "", "| row | mean | median | p75 | p95 | s per pair |", "|---|---|---|---|---|---|"]
    for k, first in enumerate(per_case[0]):
        errs = [rows[k]["errors"] for rows in per_case]
        median, p75, p95 = np.percentile(np.concatenate(errs), [50, 75, 95])
        mean = float(np.mean([e.mean() for e in errs]))
        secs = float(np.mean([rows[k]["seconds"] for rows in per_case]))
        lines.append(f"| {first['row']} | {mean:.2f} | {median:.2f} | {p75:.2f} | {p95:.2f} | {secs:.1f} |")
    return "\n".join(lines)


def probe(record: str | None, n_pairs: int, shared: Path) -> str:
    """What the network reads from the fixed cloud, on the first ``n_pairs`` validation pairs of a training run
    (with the training's pre-alignment stand-in): the end-point error (mm, spline model) with the pair's fixed
    cloud, with an *exact* fixed cloud (the moving sample moved by its ground truth: the same points, a trivial
    correspondence), and the mean predicted displacement when the fixed cloud is the moving cloud itself (the
    answer is 0). An exact-fixed error near the own-fixed one says the network does not resolve correspondences it
    is handed, whatever the sampling."""
    from RobotSlicer.Logic.drobot.data import validation_seeds
    from RobotSlicer.Logic.drobot.weights import DEFAULT_RECORD, load_network

    model = load_network(str(record or DEFAULT_RECORD))[0].eval()
    tree = shared_source_tree(shared)
    cfg = DataConfig(n_points=model.config.n_points)
    lines = ["| validation pair | identity | own fixed | exact fixed | fixed = moving: mean prediction |",
             "|---|---|---|---|---|"]

    def tensor(a):
        return torch.as_tensor(a, dtype=torch.float32)

    with torch.no_grad():
        for seed in validation_seeds(n_pairs):
            p = make_pair(seed, cfg, tree)
            x, rx, flow = tensor(p.moving), tensor(p.moving_radius), tensor(p.flow)
            own = model(x, rx, tensor(p.fixed), tensor(p.fixed_radius)).spline
            exact = model(x, rx, x + flow, rx).spline
            same = model(x, rx, x, rx).spline
            lines.append(f"| {seed} ({p.kind}) | {flow.norm(dim=1).mean():.2f} | {(own - flow).norm(dim=1).mean():.2f}"
                         f" | {(exact - flow).norm(dim=1).mean():.2f} | {same.norm(dim=1).mean():.2f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--datasets", default=",".join(DATASETS))
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--no-srobot", action="store_true")
    parser.add_argument("--json", default=None)
    parser.add_argument("--weights", default=None, help="a weights record to compare (default: the shipped one)")
    parser.add_argument("--rows", choices=("all", "network", "paper"), default="all",
                        help="network: only affine and the rows that read the weights; paper: those without the "
                             "density refinement")
    parser.add_argument("--passes", type=int, default=None,
                        help="drobot.network_passes (default: the lung preset's)")
    parser.add_argument("--probe", type=int, default=0, metavar="N",
                        help="only the probe of what the network reads from the fixed cloud, on N validation pairs")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    shared = Path(os.environ.get("ROBOTSLICER_SHARED", Path(__file__).resolve().parents[2] / "shared"))
    options = build_config("lung", []).registration
    if args.weights is not None:
        options = dataclasses.replace(options, drobot=dataclasses.replace(options.drobot, weights=args.weights))
    if args.passes is not None:
        options = dataclasses.replace(options, drobot=dataclasses.replace(options.drobot,
                                                                          network_passes=args.passes))
    if args.probe:
        print(probe(args.weights, args.probe, shared))
        return
    names = [d for d in args.datasets.split(",") if d]
    unknown = set(names) - set(DATASETS)
    if unknown:
        raise SystemExit(f"--datasets: unknown {sorted(unknown)}; expected some of {DATASETS}")
    print(f"# D-RobOT ablation ({platform.processor() or platform.machine()}, {args.threads} thread(s), "
          f"torch {torch.__version__})", flush=True)
    out, tables = {}, []
    for dataset in names:
        cases = {"heldout": lambda: heldout_cases(shared, args.pairs, args.points),
                 "heldout-ct": lambda: heldout_cases(shared, args.pairs, args.points, ct=True),
                 "shared-pair": lambda: [shared_case(shared)], "copd1": lambda: [copd1_case(shared)]}[dataset]()
        initial = [float(np.linalg.norm(c[3] - c[4], axis=1).mean()) for c in cases]
        per_case = [ablation(c, options, not args.no_srobot, args.rows == "all", args.rows != "paper")
                    for c in cases]
        title = f"{dataset} ({len(cases)} pair(s), initial mean TRE {np.mean(initial):.2f} mm)"
        tables.append(table(title, per_case))
        print(tables[-1], flush=True)
        out[dataset] = [[{"row": r["row"], "mean": float(r["errors"].mean()), "seconds": r["seconds"]}
                         for r in rows] for rows in per_case]
    print("\n\n".join(tables))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
