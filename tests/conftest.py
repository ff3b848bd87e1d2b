"""Shared fixtures, on the helpers of ``helpers.py`` (synthetic clouds, PLY writers, shared data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from helpers import CLOUDS, EXAMPLE_CLOUD, SHARED_DATA, write_ply_file


@pytest.fixture
def make_cloud():
    """``make_cloud(kind, **kwargs) -> (points, normals)`` for kind in ``CLOUDS``."""

    def make(kind: str = "sphere", **kwargs):
        return CLOUDS[kind](**kwargs)

    return make


@pytest.fixture
def ply_file(tmp_path):
    """``ply_file(vertex, name="cloud.ply", **write_ply_file_kwargs) -> Path`` in a temporary folder."""

    def make(vertex: np.ndarray, name: str = "cloud.ply", **kwargs) -> Path:
        return write_ply_file(tmp_path / name, vertex, **kwargs)

    return make


@pytest.fixture
def shared_data() -> Path:
    """The shared data folder; skips the test when it is not there."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not available at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture
def example_cloud() -> Path:
    """The small cloud shipped in ``examples/data``."""
    if not EXAMPLE_CLOUD.is_file():
        pytest.skip(f"example cloud missing: {EXAMPLE_CLOUD}")
    return EXAMPLE_CLOUD
