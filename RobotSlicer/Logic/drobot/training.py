r"""Supervised training of the D-RobOT network on synthetic pairs (paper Suppl., Eq. ``training_loss``).

**Loss.** For one pair with moving points ``x_i`` (level-0 sample), ground-truth targets ``y_i = x_i + u_i`` and
point weights ``w_i`` proportional to the vessel radius (normalised to sum 1 on each level)::

    Loss = 1/100 Reg(theta) + sum_l W^l sum_{i in level l} w_i |yhat^l_i - y^l_i|^2          (mm^2)

with ``W = (1.0, 0.8, 0.4, 0.2)`` from the finest level to the coarsest; ``yhat^l`` (l >= 1) the raw flows of the
coarser blocks. The finest level carries the two parallel level-0 estimations of the network, each with weight
``W^0``: the ``spline`` model's ``Morph(theta, x_i)`` and the ``raw`` model's level-0 flow, so that one network
serves both deformation models. ``Reg`` is the paper's squared Euclidean norm of the parameters:
``Reg = 1/C sum_l |Delta c_l|^2 + 1/N sum_i |Delta x_i|^2`` (mm^2).

**Loop** (:func:`train`). Adam; step ``k`` of the run trains on the pair of seed ``seed * 10^6 + k``
(:func:`~.data.make_pair`, generated online), so a run resumed from a checkpoint (model, optimiser, step, log)
continues exactly as it would have gone. After every epoch (``steps_per_epoch`` steps) the mean end-point error
(mm) of both models on ``n_validation`` validation pairs (seeds disjoint from the training seeds) is logged with the
epoch's mean loss, and a checkpoint is written (to a temporary name, then renamed); the best checkpoint by
validation error of the spline model (of its two passes with residual pairs, below) is kept beside it
(``best.pt``).

**Residual pairs** (``prewarp``, :func:`residual_pair`). With probability ``prewarp`` a step's moving points are first
moved part of the way, ``x'_i = x_i + a u_i`` with ``a`` uniform in ``prewarp_fraction``, and the target is the rest,
``(1 - a) u_i``: pairs that look like the input of a second pass of the network (its first prediction applied), so
that the network learns to refine a nearly aligned pair instead of adding its mean motion again
(``network_passes`` of :class:`~RobotSlicer.Logic.registration.options.DrobotOptions`). ``a`` is drawn from the
step alone (seed, step), so a resumed run draws the same.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError
from .data import VALIDATION_SEED_BASE, DataConfig, TrainingPair, make_pair, shared_source_tree, validation_seeds
from .network import CONFIGS, DrobotNet, NetworkConfig, Prediction

log = logging.getLogger(__name__)

#: The paper's level weights W^0..W^3 (finest first) and the regulariser's weight.
LEVEL_WEIGHTS = (1.0, 0.8, 0.4, 0.2)
REG_WEIGHT = 0.01
#: Training step k of a run of seed s uses the pair of seed s * SEED_STRIDE + k.
SEED_STRIDE = 1_000_000


@dataclass
class TrainConfig:
    """A training run. ``network``: ``"cpu"`` or ``"gpu"`` (:data:`~.network.CONFIGS`) or a
    :class:`~.network.NetworkConfig` as a dict; ``shared``: the shared
    data folder (its ``data/synthetic_vessel_pair`` source tree is one of the base trees; None: grown trees only).

    ``init``: a weights record (:mod:`.weights`, e.g. the shipped ``drobot_cpu.json``) whose network the run starts
    from instead of a random one (same architecture; a fresh optimiser), and ``start_step`` the step that network
    had reached (its record's ``step``): the run's steps are ``start_step .. start_step + epochs * steps_per_epoch``,
    so a continued training draws pairs the first run never saw; the cosine schedule spans the run's own steps."""

    network: str | dict = "cpu"
    epochs: int = 40
    steps_per_epoch: int = 50
    lr: float = 1e-3
    lr_final: float = 1e-4
    grad_clip: float = 10.0
    n_validation: int = 4
    seed: int = 0
    shared: str | None = None
    data: DataConfig = field(default_factory=DataConfig)
    init: str | None = None
    start_step: int = 0
    prewarp: float = 0.0
    prewarp_fraction: tuple[float, float] = (0.3, 0.9)

    def __post_init__(self) -> None:
        if not 0.0 <= float(self.prewarp) <= 1.0:
            raise InputError(f"prewarp: must be a probability in [0, 1], got {self.prewarp!r}")
        lo, hi = (float(v) for v in self.prewarp_fraction)
        if not 0.0 <= lo <= hi < 1.0:
            raise InputError(f"prewarp_fraction: expected 0 <= low <= high < 1, got {self.prewarp_fraction!r}")
        for name in ("epochs", "steps_per_epoch", "n_validation"):
            if isinstance(getattr(self, name), bool) or int(getattr(self, name)) < 1:
                raise InputError(f"{name}: must be an integer >= 1, got {getattr(self, name)!r}")
        if isinstance(self.start_step, bool) or int(self.start_step) < 0:
            raise InputError(f"start_step: must be an integer >= 0, got {self.start_step!r}")
        steps = int(self.start_step) + int(self.epochs) * int(self.steps_per_epoch)
        last = int(self.seed) * SEED_STRIDE + steps
        if self.seed < 0 or steps > SEED_STRIDE or last >= VALIDATION_SEED_BASE:
            raise InputError(f"seed, epochs, steps_per_epoch: training seeds up to {last} would reach the "
                             f"validation seeds (from {VALIDATION_SEED_BASE}); use seed < "
                             f"{VALIDATION_SEED_BASE // SEED_STRIDE - 1} and at most {SEED_STRIDE} steps")
        self.network_config()

    def network_config(self) -> NetworkConfig:
        if isinstance(self.network, dict):
            return NetworkConfig.from_dict(self.network)
        if self.network not in CONFIGS:
            raise InputError(f"network: expected one of {tuple(CONFIGS)}, got {self.network!r}")
        return CONFIGS[self.network]

    def to_dict(self) -> dict:
        out = asdict(self)
        out["data"] = {k: list(v) if isinstance(v, tuple) else v for k, v in out["data"].items()}
        return out

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        d = dict(data)
        d["data"] = DataConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.get("data", {}).items()})
        if "prewarp_fraction" in d:
            d["prewarp_fraction"] = tuple(d["prewarp_fraction"])
        return cls(**d)


def _tensors(pair: TrainingPair, device: torch.device) -> tuple[torch.Tensor, ...]:
    return tuple(torch.as_tensor(a, dtype=torch.float32, device=device)
                 for a in (pair.moving, pair.moving_radius, pair.fixed, pair.fixed_radius, pair.flow))


def residual_pair(config: TrainConfig, step: int, moving: torch.Tensor,
                  flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The step's residual pair (module docstring): ``(x + a u, (1 - a) u)`` with probability ``config.prewarp``,
    else ``(x, u)`` unchanged; (N, 3) tensors, mm. A function of ``(config.seed, step)``."""
    if config.prewarp <= 0.0:
        return moving, flow
    rng = np.random.default_rng([int(config.seed), int(step), 0x5e5])
    if rng.random() >= config.prewarp:
        return moving, flow
    a = float(rng.uniform(*config.prewarp_fraction))
    return moving + a * flow, (1.0 - a) * flow


def _weighted_sq(pred: torch.Tensor, goal: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return (w / w.sum() * ((pred - goal) ** 2).sum(1)).sum()


def training_loss(pred: Prediction, flow: torch.Tensor, radius: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """Eq. ``training_loss`` (module docstring) for one prediction; ``flow`` (N, 3) the ground truth (mm),
    ``radius`` (N,) the moving radii (point weights). Returns the loss and its terms (floats, mm^2)."""
    terms = {}
    total = flow.new_zeros(())
    for level, weight in enumerate(LEVEL_WEIGHTS[:len(pred.flows)]):
        idx = pred.index[level]
        term = _weighted_sq(pred.flows[level], flow[idx], radius[idx])
        terms[f"level{level}"] = float(term.detach())
        total = total + weight * term
    spline = _weighted_sq(pred.spline, flow, radius)
    terms["spline"] = float(spline.detach())
    reg = (pred.theta ** 2).sum(1).mean() + (pred.flows[0] ** 2).sum(1).mean()
    terms["reg"] = float(reg.detach())
    total = total + LEVEL_WEIGHTS[0] * spline + REG_WEIGHT * reg
    return total, terms


def endpoint_errors(model: DrobotNet, pairs: list[TrainingPair]) -> dict[str, float]:
    """Mean end-point error (mm, unweighted, over every moving point of every pair) of the ``spline`` and ``raw``
    models, of the identity, and of two passes of the spline model (``spline2``: the second pass on the moving points
    moved by the first, the displacements added), in eval mode."""
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    errs: dict[str, list[float]] = {"spline": [], "raw": [], "identity": [], "spline2": []}
    with torch.no_grad():
        for pair in pairs:
            x, rx, y, ry, flow = _tensors(pair, device)
            pred = model(x, rx, y, ry)
            errs["spline"].append(float((pred.spline - flow).norm(dim=1).mean()))
            errs["raw"].append(float((pred.flows[0] - flow).norm(dim=1).mean()))
            errs["identity"].append(float(flow.norm(dim=1).mean()))
            second = pred.spline + model(x + pred.spline, rx, y, ry).spline
            errs["spline2"].append(float((second - flow).norm(dim=1).mean()))
    model.train(was_training)
    return {k: float(np.mean(v)) for k, v in errs.items()}


def validation_pairs(config: TrainConfig) -> list[TrainingPair]:
    """The run's validation pairs (seeds :func:`~.data.validation_seeds`), generated once."""
    data = DataConfig(**{**asdict(config.data), "n_points": config.network_config().n_points})
    tree = shared_source_tree(config.shared)
    return [make_pair(s, data, tree) for s in validation_seeds(config.n_validation)]


def _learning_rate(config: TrainConfig, step: int) -> float:
    """Cosine decay from ``lr`` to ``lr_final`` over the run's steps (from ``start_step``)."""
    total = max(1, config.epochs * config.steps_per_epoch)
    t = min(1.0, max(0, step - config.start_step) / total)
    return config.lr_final + 0.5 * (config.lr - config.lr_final) * (1.0 + math.cos(math.pi * t))


def _worker_init() -> None:
    torch.set_num_threads(1)


def _worker_pair(seed: int, data: DataConfig, shared: str | None) -> TrainingPair:
    return make_pair(seed, data, shared_source_tree(shared))


class PairStream:
    """The training pairs of a run's steps, asked for in increasing order: the pair of step ``k`` is
    ``make_pair(seed * SEED_STRIDE + k)``, a function of its seed alone, so the stream is the same whatever
    ``workers`` is. ``workers = 0`` generates each pair when asked; ``workers > 0`` keeps ``2 workers`` pairs in
    flight in that many spawned processes (one torch thread each), which overlaps the data generation with the
    network's steps. Use as a context manager (the processes are shut down on exit). The processes are spawned (a
    fork would inherit torch's thread pools), so a script that trains with workers must guard its entry point with
    ``if __name__ == "__main__":``, as every multiprocessing script does; ``robotslicer train`` does."""

    def __init__(self, config: TrainConfig, data: DataConfig, workers: int = 0) -> None:
        if isinstance(workers, bool) or int(workers) < 0:
            raise InputError(f"workers: must be an integer >= 0, got {workers!r}")
        self.config, self.data, self.workers = config, data, int(workers)
        self._tree = shared_source_tree(config.shared)
        self._pool = None
        self._pending: dict[int, Future] = {}
        if self.workers:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_worker_init)

    def _seed(self, step: int) -> int:
        return self.config.seed * SEED_STRIDE + step

    def pair(self, step: int) -> TrainingPair:
        """The pair of ``step`` (steps must be asked for in increasing order when ``workers > 0``)."""
        if self._pool is None:
            return make_pair(self._seed(step), self.data, self._tree)
        for k in range(step, step + 2 * self.workers):
            if k not in self._pending:
                self._pending[k] = self._pool.submit(_worker_pair, self._seed(k), self.data, self.config.shared)
        try:
            return self._pending.pop(step).result()
        except BrokenProcessPool as err:
            raise RuntimeError(f"workers: a process generating the training pairs died ({err}); a script that "
                               "trains with workers must guard its entry point with "
                               "if __name__ == '__main__'") from err

    def __enter__(self) -> PairStream:
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)


def _save(path: Path, payload: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def train(config: TrainConfig, out: Path, *, resume: bool = False, progress: Callable[[int, int, str], None] | None
          = None, device: str = "cpu", workers: int = 0, time_limit_s: float | None = None) -> dict:
    """Train (or, ``resume``, continue from ``out/last.pt``) and return the log; a new run starts from the network
    of ``config.init`` when given (:class:`TrainConfig`).

    ``workers``: processes generating the pairs ahead of the steps (:class:`PairStream`; the same pairs, the same
    run). ``time_limit_s``: stop after the first epoch whose end leaves less than one more epoch's time (its last
    duration) within the limit, counted from this call; the checkpoint then resumes the run exactly, and the returned
    ``"stopped"`` is ``"time limit"`` (else ``"done"``).

    Writes ``out/last.pt`` (model, optimiser, step, log, configs) after every epoch, ``out/best.pt`` (model and
    its validation error) when the spline model's validation error improves (that of two passes, ``spline2``, in a
    run with residual pairs, ``prewarp > 0``), and ``out/log.jsonl`` (one line per
    epoch: epoch, step, mean loss and terms, validation errors, wall time). ``progress(step, total, text)`` is
    called after every step.
    """
    if time_limit_s is not None and not time_limit_s > 0:
        raise InputError(f"time_limit_s: must be positive, got {time_limit_s!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dev = torch.device(device)
    net_cfg = config.network_config()
    torch.manual_seed(config.seed)
    model = DrobotNet(net_cfg).to(dev)
    optim = torch.optim.Adam(model.parameters(), lr=config.lr)
    step, history, best = int(config.start_step), [], math.inf
    last = out / "last.pt"
    if config.init is not None and not resume:
        from .weights import load_network

        model.load_state_dict(load_network(config.init, expected=net_cfg, device=dev)[0].state_dict())
    if resume:
        if not last.exists():
            raise FileNotFoundError(f"resume: no checkpoint {last}")
        state = torch.load(last, map_location=dev, weights_only=True)
        if state["network"] != net_cfg.to_dict():
            raise InputError(f"resume: the checkpoint {last} is of another architecture")
        model.load_state_dict(state["model"])
        optim.load_state_dict(state["optimizer"])
        step, history, best = int(state["step"]), list(json.loads(state["log"])), float(state["best"])
        if json.loads(state["train"])["epochs"] != config.epochs:
            log.info("resume: the run's length changes to %d epochs", config.epochs)
    data = DataConfig(**{**asdict(config.data), "n_points": net_cfg.n_points})
    val = validation_pairs(config)
    selected = "spline2" if config.prewarp > 0 else "spline"  # the model as it is used: in two passes if so trained
    total = config.start_step + config.epochs * config.steps_per_epoch
    model.train()
    t_call = time.perf_counter()
    t_run = t_call - (history[-1]["run_s"] if history else 0.0)  # run_s counts resumed runs whole
    deadline = None if time_limit_s is None else t_call + float(time_limit_s)
    stopped = "done"
    with PairStream(config, data, workers) as stream:
        while step < total:
            t_epoch = time.perf_counter()
            sums: dict[str, float] = {}
            n = 0
            for _ in range(config.steps_per_epoch):
                if step >= total:
                    break
                pair = stream.pair(step)
                x, rx, y, ry, flow = _tensors(pair, dev)
                x, flow = residual_pair(config, step, x, flow)
                for group in optim.param_groups:
                    group["lr"] = _learning_rate(config, step)
                pred = model(x, rx, y, ry)
                loss, terms = training_loss(pred, flow, rx)
                optim.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
                optim.step()
                step += 1
                n += 1
                for k, v in {"loss": float(loss.detach()), **terms}.items():
                    sums[k] = sums.get(k, 0.0) + v
                if progress is not None:
                    progress(step, total, f"loss {float(loss.detach()):.2f}")
            errors = endpoint_errors(model, val)
            entry = {"epoch": len(history) + 1, "step": step, **{k: v / max(n, 1) for k, v in sums.items()},
                     "val_epe_spline_mm": errors["spline"], "val_epe_raw_mm": errors["raw"],
                     "val_epe_identity_mm": errors["identity"],
                     "val_epe_spline2_mm": errors["spline2"], "epoch_s": time.perf_counter() - t_epoch,
                     "run_s": time.perf_counter() - t_run}
            history.append(entry)
            with open(out / "log.jsonl", "a") as fh:
                fh.write(json.dumps(entry) + "\n")
            log.info("epoch %d: loss %.3f, validation EPE spline %.3f raw %.3f mm (identity %.3f)", entry["epoch"],
                     entry["loss"], errors["spline"], errors["raw"], errors["identity"])
            payload = {"model": model.state_dict(), "optimizer": optim.state_dict(), "step": step,
                       "log": json.dumps(history), "best": min(best, errors[selected]),
                       "network": net_cfg.to_dict(), "train": json.dumps(config.to_dict())}
            if errors[selected] < best:
                best = errors[selected]
                _save(out / "best.pt", {"model": model.state_dict(), "network": net_cfg.to_dict(), "step": step,
                                        "validation": json.dumps(errors), "train": json.dumps(config.to_dict())})
            _save(last, payload)
            if deadline is not None and step < total and time.perf_counter() + entry["epoch_s"] > deadline:
                log.info("time limit: stopping at step %d of %d (resume with --resume)", step, total)
                stopped = "time limit"
                break
    return {"history": history, "best_val_epe_spline_mm": best, "best_by": selected, "stopped": stopped}


# ------------------------------------------------------------------------------------------- command line
def add_train_arguments(parser) -> None:
    """The options of ``robotslicer train`` (``--seed``, ``--device``, ``--threads`` are the common ones)."""
    defaults = TrainConfig()
    parser.add_argument("--network", choices=tuple(CONFIGS), default=defaults.network,
                        help="architecture: cpu (4,096 points, 1,024 control points) or gpu (the paper's 60k "
                             "points, 8,192 control points)")
    parser.add_argument("--out", default="drobot_training", help="checkpoint and log folder")
    parser.add_argument("--epochs", type=int, default=None,
                        help=f"epochs of the run (default {defaults.epochs}); with --resume: a new length, the "
                             "cosine learning-rate schedule is recomputed for it from the step reached")
    parser.add_argument("--steps-per-epoch", type=int, default=defaults.steps_per_epoch)
    parser.add_argument("--lr", type=float, default=defaults.lr, help="initial Adam learning rate (cosine decay)")
    parser.add_argument("--validation-pairs", type=int, default=defaults.n_validation)
    parser.add_argument("--shared", default=None,
                        help="shared data folder whose data/synthetic_vessel_pair source tree is a base tree "
                             "(default $ROBOTSLICER_SHARED, else grown trees only)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt with its configuration")
    parser.add_argument("--init", default=None, metavar="RECORD",
                        help="start a new run from the network of a weights record (e.g. "
                             "RobotSlicer/Resources/drobot_cpu.json), counting steps on from its recorded step "
                             "(new training pairs, a fresh optimiser)")
    parser.add_argument("--ct-fraction", type=float, default=defaults.data.ct_fraction,
                        help="share of the pairs not built on the shared tree that are particles extracted from "
                             "synthetic CT pairs (default 0: grown trees only)")
    parser.add_argument("--prewarp", type=float, default=defaults.prewarp, metavar="P",
                        help="share of the steps whose moving points are first moved part of the way to their "
                             "targets (residual pairs, for networks run in several passes; default 0)")
    parser.add_argument("--data-workers", type=int, default=0,
                        help="processes generating the training pairs ahead of the steps (default 0: in the "
                             "training process); the pairs and the run are the same for any value")
    parser.add_argument("--time-limit", type=float, default=None, metavar="MINUTES",
                        help="stop at the end of the last epoch that fits in this many minutes, leaving a "
                             "checkpoint that --resume continues exactly")
    parser.add_argument("--export", default=None, metavar="FILE",
                        help="after training, write OUT/best.pt as a weights file (with its SHA-256 record)")


def run_train_command(args, reporter) -> str:
    """``robotslicer train``: train, then optionally export; returns a JSON summary."""
    out = Path(args.out)
    if args.data_workers < 0:
        raise InputError(f"--data-workers: must be >= 0, got {args.data_workers}")
    if args.time_limit is not None and not args.time_limit > 0:
        raise InputError(f"--time-limit: must be a positive number of minutes, got {args.time_limit}")
    if not 0.0 <= args.ct_fraction <= 1.0:
        raise InputError(f"--ct-fraction: must be a share in [0, 1], got {args.ct_fraction}")
    if not 0.0 <= args.prewarp <= 1.0:
        raise InputError(f"--prewarp: must be a share in [0, 1], got {args.prewarp}")
    if args.resume and args.prewarp != TrainConfig().prewarp:
        raise InputError("--prewarp: a resumed run keeps the settings of its checkpoint; start a new run (--init) "
                         "to change it")
    if args.resume and args.ct_fraction != TrainConfig().data.ct_fraction:
        raise InputError("--ct-fraction: a resumed run keeps the data of its checkpoint; start a new run (--init) "
                         "to change it")
    if args.resume:
        last = out / "last.pt"
        if not last.exists():
            raise FileNotFoundError(f"--resume: no checkpoint {last}")
        config = TrainConfig.from_dict(json.loads(torch.load(last, map_location="cpu", weights_only=True)["train"]))
        if args.epochs is not None:
            config = TrainConfig.from_dict({**config.to_dict(), "epochs": args.epochs})
    else:
        shared = args.shared or os.environ.get("ROBOTSLICER_SHARED")
        if shared is not None and not (Path(shared) / "data" / "synthetic_vessel_pair").is_dir():
            raise FileNotFoundError(f"--shared: no data/synthetic_vessel_pair in {shared}")
        if args.epochs is None:
            args.epochs = TrainConfig().epochs
        for name in ("epochs", "steps_per_epoch", "validation_pairs"):
            if getattr(args, name) < 1:
                raise InputError(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
        if (out / "last.pt").exists():
            raise InputError(f"--out: {out} already holds a run (last.pt); pass --resume or another folder")
        init, start_step = None, 0
        if args.init is not None:
            from .weights import read_record

            record = read_record(args.init)
            init, start_step = str(Path(args.init).resolve()), int(record.get("step", 0))
        config = TrainConfig(network=args.network, epochs=args.epochs, steps_per_epoch=args.steps_per_epoch,
                             lr=args.lr, n_validation=args.validation_pairs, seed=args.seed or 0,
                             shared=None if shared is None else str(Path(shared).resolve()), init=init,
                             start_step=start_step, prewarp=args.prewarp,
                             data=DataConfig(ct_fraction=args.ct_fraction))
    device = "cpu" if args.device in (None, "auto") and not torch.cuda.is_available() else (
        "cuda" if args.device in (None, "auto") else args.device)
    total = config.epochs * config.steps_per_epoch
    with reporter.stage("training", total=total) as stage:
        done = {"step": config.start_step}
        if args.resume:
            done["step"] = int(torch.load(out / "last.pt", map_location="cpu", weights_only=True)["step"])
            stage.advance(done["step"] - config.start_step)

        def progress(step: int, total: int, text: str) -> None:
            stage.advance(step - done["step"])
            done["step"] = step

        result = train(config, out, resume=args.resume, progress=progress, device=device, workers=args.data_workers,
                       time_limit_s=None if args.time_limit is None else 60.0 * args.time_limit)
    summary = {"out": str(out), "epochs": len(result["history"]), "stopped": result["stopped"],
               "best_val_epe_spline_mm": result["best_val_epe_spline_mm"], "best_by": result["best_by"],
               "last": result["history"][-1] if result["history"] else None}
    if args.export:
        from .weights import export_weights

        summary["export"] = export_weights(out / "best.pt", Path(args.export))
    return json.dumps(summary, indent=2)
