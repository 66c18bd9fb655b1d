"""The shipped D-RobOT weights: a torch file in ``RobotSlicer/Resources/`` and its record (JSON beside it).

The record ``drobot_cpu.json`` states the weights file's name, its SHA-256, the architecture
(:class:`~.network.NetworkConfig` as a dict), the validation error it was shipped with and a summary of its
training. :func:`load_network` refuses, with an error naming the file, a weights file that is missing, whose
SHA-256 differs from the record, whose stored architecture differs from the record's (or from the one asked for), or
whose tensors do not fit the architecture. Files are read with ``torch.load(weights_only=True)``: no code runs.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch

from ..errors import InputError
from .network import DrobotNet, NetworkConfig

#: The folder of the shipped weights and the record of the default network.
RESOURCES = Path(__file__).resolve().parents[2] / "Resources"
DEFAULT_RECORD = RESOURCES / "drobot_cpu.json"
#: ``format`` field of a weights file.
FORMAT = "robotslicer-drobot-weights"


def sha256(path: Path) -> str:
    """Hex SHA-256 of the bytes of ``path``."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_record(record: Path | str = DEFAULT_RECORD) -> dict:
    """The JSON record of a weights file (``FileNotFoundError`` / ``ValueError`` naming it when absent or bad)."""
    record = Path(record)
    if not record.exists():
        raise FileNotFoundError(f"D-RobOT weights record {record} is missing")
    try:
        data = json.loads(record.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"D-RobOT weights record {record}: not valid JSON ({exc})") from exc
    for key in ("weights", "sha256", "network"):
        if key not in data:
            raise InputError(f"D-RobOT weights record {record}: no '{key}' field")
    return data


def load_network(record: Path | str = DEFAULT_RECORD, expected: NetworkConfig | None = None,
                 device: str | torch.device = "cpu") -> tuple[DrobotNet, dict]:
    """The network of a weights record, in eval mode, and the record (module docstring for the checks)."""
    rec = read_record(record)
    path = Path(record).parent / rec["weights"]
    if not path.exists():
        raise FileNotFoundError(f"D-RobOT weights file {path} is missing (named by {record})")
    digest = sha256(path)
    if digest != rec["sha256"]:
        raise InputError(f"D-RobOT weights file {path}: SHA-256 {digest} does not match the recorded "
                         f"{rec['sha256']} (corrupted or replaced; re-export it with robotslicer train --export)")
    config = NetworkConfig.from_dict(rec["network"])
    if expected is not None and config != expected:
        raise InputError(f"D-RobOT weights file {path}: architecture {config} is not the expected {expected}")
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # an unpickling error, a truncated archive
        raise InputError(f"D-RobOT weights file {path}: cannot be read as weights ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise InputError(f"D-RobOT weights file {path}: not a {FORMAT} file")
    if NetworkConfig.from_dict(payload["network"]) != config:
        raise InputError(f"D-RobOT weights file {path}: its architecture differs from the record {record}")
    model = DrobotNet(config)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as exc:
        raise InputError(f"D-RobOT weights file {path}: tensors do not fit the architecture ({exc})") from exc
    return model.to(device).eval(), rec


def export_weights(checkpoint: Path, target: Path, extra: dict | None = None) -> dict:
    """Write the model of a training checkpoint (``best.pt``) as a weights file ``target`` and its record
    ``target.with_suffix('.json')`` (SHA-256, architecture, validation error, training summary); returns the
    record. Both are written to temporary names, then renamed."""
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "version": 1, "network": state["network"],
               "state_dict": {k: v.contiguous() for k, v in state["model"].items()}}
    tmp = target.with_name(target.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, target)
    record = {"weights": target.name, "sha256": sha256(target), "network": state["network"],
              "step": int(state["step"]), "validation": json.loads(state["validation"]),
              "training": json.loads(state["train"]), **(extra or {})}
    rec_path = target.with_suffix(".json")
    tmp = rec_path.with_name(rec_path.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(tmp, rec_path)
    return record
