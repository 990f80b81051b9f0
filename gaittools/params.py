"""Loading the study parameters (params.yaml) for stages and tests."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

DEFAULT_PARAMS_PATH = Path("params.yaml")


def load_params(path: str | Path = DEFAULT_PARAMS_PATH) -> dict[str, Any]:
    """Read a params YAML file into a dict; a missing or malformed file is a clear error."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: params file not found")
    with p.open() as fh:
        params = yaml.safe_load(fh)
    if not isinstance(params, dict):
        raise ValueError(f"{p}: expected a mapping at the top level, got {type(params).__name__}")
    return params


def get(params: dict[str, Any], dotted: str) -> Any:
    """``get(params, "ingest.nonan.lowpass_hz")``; a missing key names the full dotted path."""
    node: Any = params
    for i, key in enumerate(dotted.split(".")):
        if not isinstance(node, dict) or key not in node:
            where = ".".join(dotted.split(".")[:i]) or "<top level>"
            raise KeyError(f"params: missing key {dotted!r} (no {key!r} under {where})")
        node = node[key]
    return node


def raw_dirs(params: dict[str, Any]) -> dict[str, Path]:
    """The raw input folders the ingestion reads, chosen by ``data.source``.

    ``synthetic`` → the simulate stage's output (``data.synthetic.*``); ``real`` → the user's files
    (``data.real.*``). Returns ``{"nonan": Path, "exo": Path}``.
    """
    source = get(params, "data.source")
    if source not in ("synthetic", "real"):
        raise ValueError(f"params: data.source must be 'synthetic' or 'real', got {source!r}")
    section = get(params, f"data.{source}")
    return {"nonan": Path(section["nonan"]), "exo": Path(section["exo"])}
