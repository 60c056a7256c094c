"""Shared test fixtures: the read-only Pegasus reference data beside the checkout."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REFERENCE_DIR = Path(
    os.environ.get(
        "QUADJAX_REFERENCE_DIR",
        Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "pegasus_trajectories",
    )
)
PROJECT_DIR = Path(__file__).resolve().parents[1]


def pegasus_csv(name: str) -> Path:
    """Path of a Pegasus reference CSV, or skip the test when the shared data is absent."""
    path = REFERENCE_DIR / name
    if not path.is_file():
        pytest.skip(f"Pegasus reference data not available ({path} missing); set QUADJAX_REFERENCE_DIR")
    return path
