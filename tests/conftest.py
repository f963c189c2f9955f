"""Shared fixtures: the paper's Section 5 rig, with and without lens distortion."""

import os

import numpy as np
import pytest
from hypothesis import settings

import spherecat as sc

#: The paper's camera: f = 16 mm on 4.65 um pixels, 1280 x 960, centred principal point.
PAPER_F = 16.0 / 4.65e-3
PAPER_SIZE = (1280, 960)
PAPER_CENTER = (-1.9, -8.6, 284.3)
PAPER_RADIUS = 50.0
#: Realistic barrel distortion with some decentring (as in tests/test_camera.py).
REALISTIC_DIST = (-0.3, 0.12, 1e-3, -5e-4, -0.02)


def paper_camera(dist=None):
    K = [[PAPER_F, 0.0, 639.5], [0.0, PAPER_F, 479.5], [0.0, 0.0, 1.0]]
    return sc.Camera(K, dist, PAPER_SIZE)


@pytest.fixture(scope="session")
def paper_mirror():
    return sc.SphericalMirror(PAPER_CENTER, PAPER_RADIUS)


@pytest.fixture(scope="session")
def paper_rig(paper_mirror):
    return sc.Rig(paper_camera(), paper_mirror)


@pytest.fixture(scope="session")
def distorted_rig(paper_mirror):
    return sc.Rig(paper_camera(REALISTIC_DIST), paper_mirror)


@pytest.fixture
def rng():
    return np.random.default_rng(20180408)


# Hypothesis draws the same examples on every run, so that a test passes or fails the
# same way in CI and on any machine (issue 9, item 16). HYPOTHESIS_PROFILE=explore draws
# fresh examples, for a deliberate search for counter-examples.
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
