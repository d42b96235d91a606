"""The C1 smoothstep against its analytic properties."""

import numpy as np

from relaynav.geometry.interpolation import smoothstep


def test_smoothstep_ends_slopes_symmetry_and_clipping():
    u = np.linspace(0.0, 1.0, 1001)
    s = smoothstep(u)
    assert smoothstep(0.0) == 0.0 and smoothstep(1.0) == 1.0 and smoothstep(0.5) == 0.5
    assert np.all(np.diff(s) >= 0.0)  # monotonic
    assert np.allclose(s + smoothstep(1.0 - u), 1.0, atol=1e-15)  # point symmetry about (1/2, 1/2)
    h = 1e-6  # zero slope at both ends (no jump of a weight's rate), 3/2 at the middle
    assert abs(smoothstep(h) / h) < 1e-5 and abs((1.0 - smoothstep(1.0 - h)) / h) < 1e-5
    assert abs((smoothstep(0.5 + h) - smoothstep(0.5 - h)) / (2 * h) - 1.5) < 1e-6
    assert smoothstep(-3.0) == 0.0 and smoothstep(7.0) == 1.0 and smoothstep(np.array([])).shape == (0,)
