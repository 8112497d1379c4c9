"""Fixtures for the CANopen driver tests: a private virtual bus per test and a frame recorder."""

from __future__ import annotations

import sys
import uuid
from pathlib import Path

import pytest

# The HAL contract suites live with the HAL tests; the CANopen drivers must pass them too.
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "cell" / "hal"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from co_helpers import BusMonitor  # noqa: E402


@pytest.fixture
def channel() -> str:
    return f"layup-co-{uuid.uuid4().hex[:10]}"


@pytest.fixture
def monitor(channel):
    m = BusMonitor(channel)
    yield m
    m.close()
