"""Content-addressed cache of finished study runs (NOT a DVC output; git-ignored).

A run's address is the SHA-256 of its key: the hashes of its inputs (the participant's prepared
table, the starting model's weights) and every setting that changes its result (candidate,
seed, batch sizes, window, :data:`CACHE_VERSION`). Layout: ``<root>/<kind>/<aa>/<hash>.json`` (the
JSON result and the key itself) and, for runs with tensors, ``<hash>.pt`` beside it (written first;
the JSON is the completion mark). Both are written atomically, so an interrupted ``dvc repro`` keeps
every finished run and loses only those in flight; a second ``dvc repro`` after a params change that
touches only the selection or the tables trains nothing.

Bump :data:`CACHE_VERSION` when the numerics of a run change (DVC reruns the stage on a code change,
but only the version tells the cache that old results are stale).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from gaittools._atomic import save_torch, write_json

CACHE_VERSION = 2


def canonical(obj: Any) -> str:
    """Canonical JSON (sorted keys, no spaces) of a key; floats by repr, so 1e-4 != 1.0001e-4."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def key_hash(key: Any) -> str:
    return hashlib.sha256(canonical({"cache_version": CACHE_VERSION, "key": key}).encode()).hexdigest()


def frame_hash(frame: pd.DataFrame) -> str:
    """SHA-256 of a table's content (columns, dtypes, values, row order; not its index)."""
    h = hashlib.sha256()
    h.update(canonical([[str(c), str(frame[c].dtype)] for c in frame.columns]).encode())
    h.update(pd.util.hash_pandas_object(frame, index=False).to_numpy().tobytes())
    return h.hexdigest()


def state_hash(state: dict[str, torch.Tensor], *, extra: Any = None) -> str:
    """SHA-256 of a model's state dict (names, dtypes, shapes, bytes) and ``extra`` (arch, config)."""
    h = hashlib.sha256(canonical(extra).encode())
    for k in sorted(state):
        t = state[k].detach().cpu().contiguous()
        h.update(f"{k}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


class Cache:
    """Finished runs under ``root``; ``None`` root: a cache that keeps nothing."""

    def __init__(self, root: str | Path | None) -> None:
        self.root = None if root is None else Path(root)

    def _paths(self, kind: str, h: str) -> tuple[Path, Path]:
        assert self.root is not None
        d = self.root / kind / h[:2]
        return d / f"{h}.json", d / f"{h}.pt"

    def get(self, kind: str, h: str, *, tensors: bool = True) -> dict[str, Any] | None:
        """The stored result ``{"meta": …, "tensors": {…}}`` (``tensors=False``: the JSON part only, the
        tensor file only checked to exist), or None when absent or unreadable."""
        if self.root is None:
            return None
        js, pt = self._paths(kind, h)
        if not js.is_file():
            return None
        try:
            doc = json.loads(js.read_text())
            if doc.get("has_tensors") and not pt.is_file():
                return None
            want = tensors and doc.get("has_tensors")
            data = torch.load(pt, map_location="cpu", weights_only=True) if want else {}
        except Exception:  # a damaged entry is recomputed, never trusted
            return None
        return {"meta": doc["meta"], "tensors": data}

    def put(self, kind: str, h: str, result: dict[str, Any], *, key: Any = None) -> None:
        if self.root is None:
            return
        js, pt = self._paths(kind, h)
        tensors = result.get("tensors") or {}
        if tensors:
            save_torch(pt, tensors)
        write_json(js, {"key": key, "meta": result["meta"], "has_tensors": bool(tensors)})


def as_numpy(t: Any) -> np.ndarray:
    return t.numpy() if isinstance(t, torch.Tensor) else np.asarray(t)


__all__ = ["CACHE_VERSION", "Cache", "as_numpy", "canonical", "frame_hash", "key_hash", "state_hash"]
