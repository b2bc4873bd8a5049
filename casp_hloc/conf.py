"""Configuration helpers: strict merging, CLI overrides and fingerprints.

``merge(defaults, overrides)`` returns a NEW nested dict; a key of ``overrides``
that is not in ``defaults`` raises ``ValueError`` listing the valid keys. Nothing
ever writes into the dicts it is given.
"""
from __future__ import annotations

import ast
import copy
import hashlib
import json
from typing import Any, Iterable, Mapping


def merge(defaults: Mapping[str, Any], overrides: Mapping[str, Any] | None = None,
          path: str = "") -> dict:
    """Deep-merge ``overrides`` into a copy of ``defaults``; unknown keys raise."""
    out = copy.deepcopy(dict(defaults))
    for key, value in (overrides or {}).items():
        where = f"{path}{key}"
        if key not in out:
            raise ValueError(
                f"Unknown configuration key '{where}'. Valid keys here: {sorted(out)}"
            )
        if isinstance(out[key], Mapping) and isinstance(value, Mapping):
            out[key] = merge(out[key], value, path=where + ".")
        else:
            out[key] = copy.deepcopy(value)
    return out


def parse_overrides(items: Iterable[str]) -> dict:
    """Parse ``["a.b=1", "c='x'"]`` into a nested dict (values via ``ast.literal_eval``)."""
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"Override '{item}' is not of the form key.sub=value")
        key, raw = item.split("=", 1)
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw  # plain strings need no quotes
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


def fingerprint(conf: Mapping[str, Any]) -> str:
    """Stable short hash of a conf (sorted JSON)."""
    blob = json.dumps(conf, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def to_json(conf: Mapping[str, Any]) -> str:
    return json.dumps(conf, sort_keys=True, default=str)
