"""Shared test fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

_NEXUS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "vicon-nexus-pyomeca"


@pytest.fixture(scope="session")
def nexus_dir() -> Path:
    """The real Vicon Nexus trial (pyomeca); skips where ../shared/data is absent (a user's clone)."""
    if not (_NEXUS / "markers.csv").is_file():
        pytest.skip(f"real Nexus trial not found at {_NEXUS} (only present in the project's CI)")
    return _NEXUS
