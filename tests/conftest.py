"""Shared test fixtures: where the real data lives (skipping when it is absent). The folder is
``$EDGERANGE_DATA`` when set, else ``../shared/data`` beside the repository (tests/data_paths.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.data_paths import SHARED_DATA


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent (set EDGERANGE_DATA to where it is)")
    return SHARED_DATA
