"""Fixtures for the data tests."""
from __future__ import annotations

import pytest

from data_helpers import four_episodes


@pytest.fixture
def episodes():
    """Four episodes: normal (20), shorter than a chunk (5), single-step (1), another task (17)."""
    return four_episodes()
