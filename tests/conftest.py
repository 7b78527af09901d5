"""Shared pytest fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared data folder, or skip the test when it is absent.

    ``$POTMAP_SHARED_DATA`` wins if set; otherwise ``<repo root>/../shared/data``, i.e. the
    ``shared/`` folder next to the repository checkout.
    """
    env = os.environ.get("POTMAP_SHARED_DATA")
    root = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"
    if not root.is_dir():
        pytest.skip(f"shared data folder not found at {root} (set POTMAP_SHARED_DATA)")
    return root
