"""Shared fixtures: the paper's worked example and realistic floor cameras."""

import numpy as np
import pytest

from floorcal import exact_map, worked_example
from floorcal.synthetic import Camera


@pytest.fixture(scope="session")
def trikol():
    """The paper's worked example (data/trikol.json)."""
    return worked_example()


@pytest.fixture(scope="session")
def trikol_map(trikol):
    """The exact full-frame map of the worked example."""
    return exact_map(trikol.quad, frame=trikol.frame)


@pytest.fixture(scope="session")
def camera_maps():
    """Maps of 50 seeded random floor cameras (cm), with their cameras."""
    rng = np.random.default_rng(20070039)
    cameras = [Camera.random(rng) for _ in range(50)]
    return [(camera, camera.floor_map()) for camera in cameras]
