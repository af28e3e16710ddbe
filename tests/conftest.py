"""Shared pytest setup.

Grain workers read absl flags, so flags are parsed before any test runs.
"""

import pathlib
import sys

import pytest
from absl import flags

flags.FLAGS(sys.argv[:1], known_only=True)

SHARED_DATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"
SEVEN_SCENES = SHARED_DATA / "7scenes-sample"


@pytest.fixture(scope="session")
def seven_scenes_root():
    """Path of the real 7-Scenes sample; skips when `../shared` is absent."""
    if not (SEVEN_SCENES / "seq-01").is_dir():
        pytest.skip(f"7-Scenes sample not found at {SEVEN_SCENES}")
    return SEVEN_SCENES
