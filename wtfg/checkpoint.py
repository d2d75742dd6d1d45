"""Checkpoints that stay valid when a run is interrupted: written to a temporary file, then renamed."""

from __future__ import annotations

import os
from pathlib import Path

import torch


def save_checkpoint(path: str | os.PathLike, state: dict) -> Path:
    """Write ``state`` (tensors, state dicts, plain values) atomically: a reader sees the old or the new file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (``weights_only``: tensors and plain values), with a
    clear error for a bad file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:  # plain data only: loading a file someone hands you must not run code
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several kinds for a damaged or non-data file
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{path}: not a readable wtfg checkpoint of plain data ({type(err).__name__}: {first}); "
                         "pass a model.pt written by `wtfg train`, or delete a damaged checkpoint.pt to start the "
                         "run over") from None
