"""Fixtures shared by the test modules."""

import pytest


@pytest.fixture(scope="module")
def sim():
    """A free-camera simulator of the default scene at 320x240 (one per test module:
    a process holds only one EGL simulator at a time, closed before the next module)."""
    from relaynav.sim.scene import load_scene
    from relaynav.sim.simulator import Simulator

    s = Simulator(load_scene("poster-wall"), robot="free", width=320, height=240)
    yield s
    s.close()
