"""Where the tests find the real data: ``$EDGERANGE_DATA`` when set, else ``../shared/data``
beside the repository. Tests that need a part of it skip when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """The real-data folder: the environment variable EDGERANGE_DATA, else ../shared/data."""
    env = os.environ.get("EDGERANGE_DATA")
    return Path(env).expanduser().resolve() if env else REPO.parent / "shared" / "data"


SHARED_DATA = shared_data_dir()
