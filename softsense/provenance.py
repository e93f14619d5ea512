"""Provenance records: every generated file records the config, seed and version that made it."""

from __future__ import annotations

import datetime as _dt
import json
import platform
from typing import Any

from softsense import __version__

__all__ = ["provenance", "to_json"]


def provenance(*, tool: str, config: Any = None, seed: int | None = None, **extra: Any) -> dict[str, Any]:
    """A JSON-serialisable record of what produced a file.

    Parameters
    ----------
    tool : the command or function that made the file (e.g. ``"softsense simulate"``)
    config : the full configuration used (must be JSON-serialisable)
    seed : the random seed, if any
    extra : further fields (inputs, robot, layout id, ...)
    """
    rec: dict[str, Any] = {
        "softsense_version": __version__,
        "tool": tool,
        "seed": seed,
        "config": config,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "python": platform.python_version(),
    }
    rec.update(extra)
    return rec


def to_json(obj: Any) -> str:
    """Serialise ``obj`` to JSON, turning numpy scalars/arrays into plain lists and numbers."""
    def default(o: Any) -> Any:
        try:
            import numpy as np
        except ImportError:  # pragma: no cover
            raise TypeError(type(o))
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        if hasattr(o, "__fspath__"):
            return str(o)
        raise TypeError(f"not JSON-serialisable: {type(o).__name__}")
    return json.dumps(obj, default=default, sort_keys=True)
