"""Shared pytest fixtures."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest


def digests_under_hash_seeds(code: str, hash_seeds=("1", "2")) -> list[str]:
    """Run ``code`` (which prints one sha256 hex digest) in fresh interpreters, one per
    ``PYTHONHASHSEED``, and return what each printed."""
    digests = []
    for hash_seed in hash_seeds:
        env = {**os.environ, "PYTHONHASHSEED": hash_seed}
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             timeout=120, env=env)
        assert out.returncode == 0, out.stderr
        digests.append(out.stdout.strip())
    assert all(len(d) == 64 for d in digests), digests
    return digests


def abhm(**params):
    """An ``AutomorphingHilbertMap`` from an option dict whose config fields may be named flat
    (``n_steps=10``), routed into their configs as the model registry does (no warning)."""
    from potmap.models.abhm import AutomorphingHilbertMap, grouped_params

    return AutomorphingHilbertMap(**grouped_params(params))


def no_return_scans(n: int = 4) -> list:
    """``n`` scans (max range 20 m) whose beams on the left return nothing and whose others hit
    a wall 3 m ahead: a scene for the free space of beams without a return."""
    import numpy as np

    from potmap.data import Scan

    angles = np.linspace(-np.pi / 2, np.pi / 2, 61)
    ranges = np.where(angles > 0.1, 20.0, 3.0 / np.maximum(np.cos(angles), 0.2))
    return [Scan([0.1 * i, 0.0, 0.0], angles, ranges, max_range=20.0) for i in range(n)]


def pytest_collection_modifyitems(config, items):
    """Every test that uses the ``shared_data`` fixture carries the ``shared_data`` marker
    (so ``-m "not shared_data"`` deselects exactly the tests that need ../shared/data)."""
    for item in items:
        if "shared_data" in getattr(item, "fixturenames", ()) and \
                item.get_closest_marker("shared_data") is None:
            item.add_marker(pytest.mark.shared_data)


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


@pytest.fixture(scope="session")
def town_transfer():
    """6 BHM atoms from 40 simulated town1 scans, and a 14-scan town2 target (180 beams)."""
    from potmap.sim import simulate
    from potmap.transport import build_atoms

    src = simulate("town1", n_scans=40, n_beams=180, seed=0)
    tgt = simulate("town2", n_scans=14, n_beams=180, seed=1)
    atoms = build_atoms([src], n_atoms=6, source_model="bhm", hinge_spacing=1.0)
    return atoms, tgt
