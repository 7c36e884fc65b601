"""Weights files: a plain dict of tensors and JSON-able metadata, so ``torch.load(..., weights_only=True)`` reads it.

Layout of a ``.pt`` file::

    {"format": "carotid-weights", "format_version": 1, "kind": "detector" | "segmenter",
     "arch": {...constructor arguments and input size...}, "state_dict": {...},
     "info": {"version": ..., "checksum": sha256 of the state tensors, "trained": ..., "data": ..., ...}}

The checksum is over the tensors' bytes in key order; it is recomputed on load, so a damaged or edited file
is refused, and it names which training made the weights.
"""

from __future__ import annotations

import hashlib
import logging
from importlib import resources
from pathlib import Path
from typing import Any

import torch

log = logging.getLogger(__name__)

FORMAT = "carotid-weights"
FORMAT_VERSION = 1


def default_path(kind: str) -> Path:
    """The weights shipped in the package for ``kind`` ("detector" or "segmenter")."""
    return Path(str(resources.files("pipeline.models") / "weights" / f"{kind}.pt"))


def state_checksum(state: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(state):
        t = state[k].detach().cpu().contiguous()
        h.update(k.encode())
        h.update(str(t.dtype).encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


def save_weights(path: Path, *, kind: str, arch: dict[str, Any], state: dict[str, torch.Tensor],
                 info: dict[str, Any]) -> dict[str, Any]:
    """Write a weights file; returns the info with its checksum filled in."""
    state = {k: v.detach().cpu().clone() for k, v in state.items()}
    info = dict(info, checksum=state_checksum(state))
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": kind, "arch": dict(arch),
               "state_dict": state, "info": info}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    torch.save(payload, tmp)
    tmp.replace(path)
    return info


def load_weights(path: Path | None, kind: str) -> dict[str, Any]:
    """Read and verify a weights file of ``kind``; None reads the shipped one."""
    p = default_path(kind) if path is None else Path(path)
    if not p.is_file():
        hint = ("the package ships them in pipeline/models/weights; reinstall it, or train with "
                f"`carotid train {kind}`") if path is None else "check the path"
        raise FileNotFoundError(f"no {kind} weights at {p}: {hint}")
    payload = torch.load(p, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{p} is not a carotid weights file (no 'format': {FORMAT!r})")
    if payload.get("kind") != kind:
        raise ValueError(f"{p} holds {payload.get('kind')!r} weights, not {kind!r}")
    if int(payload.get("format_version", 0)) > FORMAT_VERSION:
        raise ValueError(f"{p} has format version {payload['format_version']}; this program reads up to "
                         f"{FORMAT_VERSION}: update the program")
    want = payload["info"].get("checksum")
    got = state_checksum(payload["state_dict"])
    if want != got:
        raise ValueError(f"{p} is damaged: its checksum {want} does not match its tensors ({got})")
    return payload
