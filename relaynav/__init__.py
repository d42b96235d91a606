"""relaynav: bring an eye-in-hand camera to a goal view through relay images.

Implements Mezouar & Chaumette, "Optimal Camera Trajectory with Image-Based Control"
(IJRR 2003), with the corrections of the project's planning-math specification.
Subpackages, one per concept: ``geometry`` (camera model, rotations, collineations),
``planning`` (optimal and potential-field image trajectories), ``servo`` (control laws),
``sim`` (PyBullet workspace), ``features`` (Harris + local invariants), ``database``
(image store, graph, relay queries), ``logs`` (MCAP), ``cli``.
"""

__version__ = "0.1.0"
