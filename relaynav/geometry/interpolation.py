"""The C1 smoothstep ``3u^2 - 2u^3``: the minimum-acceleration timing law of the planned path
(spec section 3) and every weight that must enter or leave without a jump (the relays'
hand-overs and feature sources of spec sections 4 and 8, the servo's feature fading, the
blends of a replan and of a calibrating excursion)."""

from __future__ import annotations

import numpy as np

__all__ = ["smoothstep"]


def smoothstep(u):
    """``3u^2 - 2u^3`` of ``u`` clipped to [0, 1]: 0 -> 1 with zero slope at both ends (C1).
    A scalar in, a numpy float out; an array in, an array out."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)
