"""Fixtures shared by the test modules, and the hypothesis profiles.

Locally hypothesis draws new examples every run (and replays the failures it saved);
under CI (the ``CI`` environment variable set) it is derandomized, so that a submission's
CI run is reproducible: a case found locally is fixed, not left to chance in CI.
"""

import os

import pytest
from hypothesis import settings

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture(scope="module")
def sim():
    """A free-camera simulator of the default scene at 320x240 (one per test module:
    a process holds only one EGL simulator at a time, closed before the next module)."""
    from relaynav.sim.scene import load_scene
    from relaynav.sim.simulator import Simulator

    s = Simulator(load_scene("poster-wall"), robot="free", width=320, height=240)
    yield s
    s.close()
