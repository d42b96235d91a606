"""The xArm6 along a camera path: joint limits and self-collision (relaynav.sim.collision).

Ground truth: camera paths made from known joint paths (linear in joint space), so where
a joint nears its limit is known analytically; self-collision is confirmed by the
simulator's own check (another PyBullet client) at the joints the check reports.
"""

import numpy as np
import pytest

from relaynav.sim.collision import DEFAULT_LIMIT_MARGIN_RAD, check_arm_path
from relaynav.sim.kinematics import ArmKinematics

Q_HOME = np.array([0.0, -0.3, -1.2, 0.0, 1.5, 0.0])


@pytest.fixture(scope="module")
def kin():
    k = ArmKinematics()
    yield k
    k.close()


def joint_path(kin, q_a, q_b, m):
    s = np.linspace(0.0, 1.0, m)
    q = q_a[None] + s[:, None] * (q_b - q_a)[None]
    return s, q, np.stack([kin.fk(qi) for qi in q])


def test_a_path_in_mid_range_is_clear(kin):
    q_b = Q_HOME + np.array([0.4, 0.2, -0.2, 0.3, -0.3, 1.0])
    t, q, T = joint_path(kin, Q_HOME, q_b, 30)
    chk = check_arm_path(kin, T, Q_HOME, t)
    assert chk.ok, [i.describe() for i in chk.issues]
    # the continuation recovers the joints the path was made from
    assert np.abs(chk.q_rad - q).max() < 1e-3
    lim = kin.joint_limits
    assert np.allclose(chk.joint_margin_rad, np.minimum(q - lim[:, 0], lim[:, 1] - q).min(axis=0), atol=1e-3)


def test_a_joint_nearing_then_passing_its_limit_is_named_where(kin):
    lim = kin.joint_limits
    up3 = lim[2, 1]   # joint 3's upper limit (0.192 rad): one of the binding ones
    q_b = Q_HOME.copy()
    q_b[2] = up3 + 0.1   # the joint path passes the limit by 0.1 rad
    t, q, T = joint_path(kin, Q_HOME, q_b, 41)
    chk = check_arm_path(kin, T, Q_HOME, t)
    (iss,) = [i for i in chk.issues if i.kind == "joint_limit"]
    assert iss.what.startswith("joint 3, upper limit")
    near = np.flatnonzero(up3 - q[:, 2] < DEFAULT_LIMIT_MARGIN_RAD)
    assert iss.t_first == pytest.approx(t[near[0]]) and iss.t_last == pytest.approx(1.0)
    assert iss.worst == pytest.approx(-0.1, abs=2e-3) and iss.t_worst == pytest.approx(1.0)
    assert "past it" in iss.describe()
    assert chk.joint_margin_rad[2] == pytest.approx(-0.1, abs=2e-3)


def test_links_touching_are_named_and_the_simulator_agrees(kin):
    from relaynav.sim.simulator import Simulator

    # from the home joints to a configuration whose wrist folds back onto the upper arm
    # (found by sampling joint vectors within the limits)
    q_b = np.array([-0.41, -0.88, 0.04, 0.91, 2.68, -0.09])
    t, q, T = joint_path(kin, Q_HOME, q_b, 25)
    chk = check_arm_path(kin, T, Q_HOME, t)
    touching = {i.what: i for i in chk.issues if i.kind == "self_collision"}
    assert "link2-link6" in touching, [i.describe() for i in chk.issues]
    first = min(i.t_first for i in touching.values())
    k = int(np.flatnonzero(np.isclose(t, first))[0])
    assert 0 < k and all(i.t_last == pytest.approx(1.0) for i in touching.values())
    assert np.abs(chk.q_rad - q).max() < 1e-3
    with Simulator("poster-wall", robot="xarm6", renderer="tiny", width=64, height=48) as sim:
        for j, expect in ((0, False), (k - 1, False), (len(t) - 1, True)):
            sim.set_joint_positions(q[j])
            # the simulator's own check (another PyBullet client) at the same clearance
            assert sim.in_self_collision(distance_m=0.005) == expect, j


def test_an_unreachable_pose_stops_the_continuation(kin):
    T0 = kin.fk(Q_HOME)
    T = np.repeat(T0[None], 10, axis=0)
    T[:, 0, 3] += np.linspace(0.0, 1.5, 10)   # 1.5 m further out: beyond the arm's reach
    chk = check_arm_path(kin, T, Q_HOME)
    assert not chk.ok and chk.q_end is None
    assert any(i.kind == "unreachable" for i in chk.issues)
