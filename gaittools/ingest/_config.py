"""Params sections → constructor keywords, with errors that name the params key."""

from __future__ import annotations

import inspect
from typing import Any


def constructor_kwargs(cfg: dict[str, Any], cls: type, section: str) -> dict[str, Any]:
    """``cfg`` as keywords of ``cls``; an unknown or missing required key names ``section.key``."""
    if not isinstance(cfg, dict):
        raise ValueError(f"params: {section} must be a mapping, got {type(cfg).__name__}")
    params = inspect.signature(cls.__init__).parameters
    allowed = {k for k in params if k != "self"}
    unknown = sorted(set(cfg) - allowed)
    if unknown:
        raise ValueError(f"params: unknown key(s) {[f'{section}.{k}' for k in unknown]}; known: {sorted(allowed)}")
    required = sorted(k for k in allowed if params[k].default is inspect.Parameter.empty and k not in cfg)
    if required:
        raise ValueError(f"params: missing key(s) {[f'{section}.{k}' for k in required]}")
    return dict(cfg)
