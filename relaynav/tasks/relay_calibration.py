"""The K of a relay run whose user does not trust their own (``--calibrate-on-the-way``).

A relay run goes through a database; the database's verified pairs are views of the
same plane from many orientations, far more of them, and better spread, than the run's
own path will show (a sweep of 100-150 views determines f to 0.05 %, spec section 9,
``relaynav db calibrate``). So the run's K is found before it starts, from the
database's views:

- the database holds a calibration (``relaynav db calibrate``): that one is used;
- it holds none: it is self-calibrated now from its pairs, starting from the user's K
  (not the K stored with the database's camera, which for a rendered sweep is the
  truth), and the result is used for this run only (the database is not written);
- its views do not determine K (the solver refuses): the user's K is kept, and said so.

The choice is reported as an :class:`~relaynav.tasks.self_calibrating.OnlineCalibrationReport`
(``relaynav run --json``'s ``calibration``, the log's ``relaynav.calibration``), its
events at t = 0: the plan is made with the calibrated K from the start, so nothing is
replanned. The path's own views are not added: next to the database's they do not move
the estimate (its 1-sigma is already a tenth of a pixel), and a relay plan made with a
wrong K is refused by the chain check before the servo starts, so there is no first
phase in which to collect them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relaynav.errors import DegenerateGeometryError, InputError
from relaynav.tasks.self_calibrating import CalibrationEvent, OnlineCalibrationReport, k_params

__all__ = ["RelayIntrinsics", "relay_intrinsics"]


@dataclass(frozen=True)
class RelayIntrinsics:
    """``K`` (3, 3) the relay run plans and servoes with, ``source`` ("db" when it came from
    the database's views, else "user"), the ``report`` of how it was chosen and the
    database's calibration it came from (None when the user's K was kept)."""

    K: np.ndarray
    source: str
    report: OnlineCalibrationReport
    database_calibration: object = None


def _report(mode, K_user, K, std, n_views, event, reason, note, estimates, refused) -> OnlineCalibrationReport:
    start = CalibrationEvent(0.0, "start", k_params(K_user), None, 0, False, "the K given by the user")
    final = CalibrationEvent(0.0, event, k_params(K), None if std is None else tuple(float(s) for s in std),
                             int(n_views), False, reason)
    return OnlineCalibrationReport(
        mode=mode, K_user_px=k_params(K_user), K_final_px=k_params(K),
        K_final_std_px=None if std is None else tuple(float(s) for s in std),
        accepted_t_s=0.0 if event == "accepted" else None, n_replans=0, n_plan_switches=1,
        n_views_kept=0, n_estimates=estimates, n_refused=refused, events=(start, final), note=note)


def relay_intrinsics(mode: str, K_user: np.ndarray, db_dir) -> RelayIntrinsics:
    """The K of a relay run through ``db_dir`` for ``--calibrate-on-the-way mode`` ("auto"
    or "explore": the same here, the database's views being the calibrating motion).

    Raises :class:`InputError` for another mode ("off" calibrates nothing).
    """
    from relaynav.database.calibrate import calibrate_database, read_calibrated_K

    if mode not in ("auto", "explore"):
        raise InputError(f"relay_intrinsics needs --calibrate-on-the-way auto or explore, got {mode!r}")
    K_user = np.asarray(K_user, dtype=float)
    stored = read_calibrated_K(db_dir)
    if stored is not None:
        return RelayIntrinsics(stored.K, "db", _report(
            mode, K_user, stored.K, stored.std_px, stored.n_views, "accepted",
            f"the database's stored self-calibration ({stored.n_views} views)",
            "K from the database's stored self-calibration", 0, 0), stored)
    try:
        cal = calibrate_database(db_dir, K_init=K_user, store=False)
    except DegenerateGeometryError as exc:
        return RelayIntrinsics(K_user, "user", _report(
            mode, K_user, K_user, None, 0, "kept_user_K", f"the database's views do not determine K: {exc}",
            "the user's K kept: the database's views do not determine K", 1, 1))
    return RelayIntrinsics(cal.K, "db", _report(
        mode, K_user, cal.K, cal.std_px, cal.n_views, "accepted",
        f"self-calibrated from the database's {cal.n_views} views before the run (the database "
        "holds no calibration; it is not written)",
        "K self-calibrated from the database's views before the run", 1, 0), cal)
