"""Optional numba: one switch and one lazy loader for the compiled kernel modules.

Every compiled path in softsense (``sim/_shell_kernels``, ``optics/_fast_kernels``, the
reduced joint, the bellows sweep, the small-scene ray engine) has a numpy twin. The numpy path
runs when numba is not importable or when the environment variable ``SOFTSENSE_NO_NUMBA`` is
set to a non-empty value (for debugging and for checking parity from the outside).
"""

from __future__ import annotations

import importlib
import logging
import os
from types import ModuleType

__all__ = ["numba_disabled", "kernel_module"]

log = logging.getLogger(__name__)

_MODULES: dict[str, ModuleType | None] = {}


def numba_disabled() -> bool:
    """True when the environment variable SOFTSENSE_NO_NUMBA is set (non-empty)."""
    return bool(os.environ.get("SOFTSENSE_NO_NUMBA"))


def kernel_module(name: str) -> ModuleType | None:
    """The kernel module ``name`` (e.g. ``"softsense.sim._shell_kernels"``), imported once, or
    None when it cannot be imported because numba is missing. Importing it imports numba; the
    kernels compile (or load from the on-disk cache) on their first call."""
    if name not in _MODULES:
        try:
            _MODULES[name] = importlib.import_module(name)
        except ImportError as exc:
            log.info("numba unavailable (%s): %s falls back to numpy", exc, name)
            _MODULES[name] = None
    return _MODULES[name]
