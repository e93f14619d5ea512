"""Fixtures for the capture tests."""

from __future__ import annotations

import pytest

from capture_helpers import make_capture

from softsense.capture.types import Capture


@pytest.fixture
def capture() -> Capture:
    return make_capture()
