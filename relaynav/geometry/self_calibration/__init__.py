"""Planar self-calibration: the intrinsics K from collineations of one plane.

Method (Triggs, "Autocalibration from planar scenes", ECCV 1998; Malis & Cipolla,
"Camera self-calibration from unknown planar structures enforcing the multiview
constraints between collineations", PAMI 2002). Conventions of spec section 1:
``G_i_0`` maps pixels of the reference view 0 to pixels of view i, ``x_i ~ G_i_0 x_0``.

The images of the plane's two circular points in view 0, ``I_0`` (complex 3-vector up to
scale), move to ``G_i_0 I_0`` in view i and lie on the image of the absolute conic
``ω = K^-T K^-1`` of the same camera in every view::

    (G_i_0 I_0)^T ω (G_i_0 I_0) = 0        (complex: 2 real equations per view)

Parametrization. With ``n`` the unit plane normal in the frame of camera 0 and
``(r1, r2)`` an orthonormal basis of the plane's directions (``r1 x r2 = n``),
``I_0 = K (r1 + i r2)``: view 0's own equation then holds identically, and the four
reals of ``I_0`` reduce to the two of ``n`` (the other two are exactly view 0's two
equations). With ``Ĥ_i = K^-1 G_i_0 K`` and ``a = Ĥ_i r1``, ``b = Ĥ_i r2``, the equation
of view i is ``(a + ib)^T (a + ib) = 0``: ``|a| = |b|`` and ``a ⊥ b``, i.e. ``Ĥ_i`` maps
the plane's orthonormal directions to an orthogonal pair of equal length, as
``Ĥ_i = R + b̄ n^T`` must. Each view's residual is the dimensionless, scale-free ratio

    r_i = (a + ib)^T (a + ib) / (a + ib)^H (a + ib)
        = (|a|^2 - |b|^2 + 2i a.b) / (|a|^2 + |b|^2),      |r_i| <= 1,

invariant to the scale of ``G_i_0`` and of ``K``; its size is of the order of the relative
error of the collineation.

Counting. The unknowns are K (fx, fy, cx, cy, zero skew: 4; 3 with square pixels) and n
(2): 6 (or 5). Each collineation gives 2 real equations: 3 collineations (4 images)
determine the 6 unknowns exactly, with no redundancy (no residual, no uncertainty, no way
to see a bad collineation); this module demands an over-determined system: at least 4
collineations (5 images), or 3 with square pixels (6 equations for 5 unknowns).

Degeneracy. A collineation that fixes the circular points (``G_i_0 I_0 ~ I_0``: same
pose, motion parallel to the plane, rotation about its normal; all fronto-parallel views)
repeats view 0's equation and adds nothing; rotations about the optical axis alone leave
the focal length free (``K diag(s, s, 1)`` explains them as well). Rather than list the
cases, the estimate is refused when the data do not determine K: the 1-sigma
uncertainty of the solution, ``σ (J^T J)^-1`` from the Jacobian at the solution, with
``σ`` the residual's standard deviation but never below :data:`SIGMA_FLOOR` (the best
accuracy of a collineation fitted on pixels), must stay below ``max_rel_std`` of the
focal lengths (and of the focal length for the principal point). In the exact cases
``J`` is rank-deficient and the uncertainty infinite; in near-degenerate ones it is
large, and the refusal follows the noise that would make K wrong.

Modules: :mod:`.model` (the residual, the plane parametrization, the start grid, input
checks), :mod:`.planar` (:func:`estimate_intrinsics_planar`, collineations to one
reference view, and its refusal rules), :mod:`.all_pairs`
(:func:`refine_intrinsics_all_pairs`, every pair at once), :mod:`.view_graph`
(:func:`collineations_to_reference`). Synthetic views of a plane for tests and tools:
:mod:`relaynav.geometry.synthetic`.
"""

from relaynav.geometry.self_calibration.all_pairs import (PairwiseSelfCalibration, refine_intrinsics_all_pairs,
                                                          view_normals_from_pairs)
from relaynav.geometry.self_calibration.model import (MAX_REL_STD, SIGMA_FLOOR, check_collineations,
                                                      check_image_size, plane_frame)
from relaynav.geometry.self_calibration.planar import SelfCalibration, estimate_intrinsics_planar
from relaynav.geometry.self_calibration.view_graph import collineations_to_reference

__all__ = ["SelfCalibration", "estimate_intrinsics_planar", "PairwiseSelfCalibration",
           "refine_intrinsics_all_pairs", "view_normals_from_pairs", "collineations_to_reference",
           "plane_frame", "check_collineations", "check_image_size", "SIGMA_FLOOR", "MAX_REL_STD"]
