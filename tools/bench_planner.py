"""Planner speed: build a plan and evaluate it per time step, against a scipy baseline.

Baseline: the same trajectory evaluated the textbook way, from 3D: interpolate the camera
pose with scipy's Slerp (rotation) and a straight line (centre), then project every 3D
point (known here; in practice reconstructed) with the intrinsics. relaynav evaluates
``h_i(q) = A0^-q [...]`` from precomputed per-point vectors (spec section 3).

    python tools/bench_planner.py [--repeat 200]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from relaynav.geometry.camera import project_points
from relaynav.geometry.synthetic import make_scene
from relaynav.planning import plan_two_view


def timeit(fn, repeat):
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def baseline_eval(T_goal_start, p_goal, K, t):
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T_goal_start[:3, :3], np.eye(3)])))
    T = np.eye(4)
    T[:3, :3] = slerp([t]).as_matrix()[0]
    T[:3, 3] = (1.0 - t) * T_goal_start[:3, 3]
    return project_points(K, T, p_goal)[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=200)
    args = ap.parse_args()
    print(f"{'n':>5} {'build ms':>9} {'eval us/step':>13} {'baseline us/step':>17} {'ratio':>7} "
          f"{'eval 100 steps us/step':>23} {'max |diff| px':>14}")
    for n in (4, 50, 500):
        n_off = 0 if n == 4 else n // 5
        scene = make_scene(1, n_plane=n - n_off, n_off=n_off, rotation_deg=120, translation_m=0.3)
        x0, xf = scene.x_start_px, scene.x_goal_px
        mask = scene.on_plane
        build = timeit(lambda: plan_two_view(x0, xf, scene.K, plane_mask=mask, normal_prior=scene.n_goal),
                       max(10, args.repeat // 10))
        plan = plan_two_view(x0, xf, scene.K, plane_mask=mask, normal_prior=scene.n_goal)
        ev = timeit(lambda: plan.points(0.37), args.repeat)
        ts = np.linspace(0, 1, 100)
        ev_vec = timeit(lambda: plan.points(ts), max(10, args.repeat // 10)) / len(ts)
        base = timeit(lambda: baseline_eval(scene.T_goal_start, scene.p_goal, scene.K, 0.37), args.repeat)
        diff = np.abs(plan.points(0.37) - baseline_eval(scene.T_goal_start, scene.p_goal, scene.K, 0.37)).max()
        print(f"{n:5d} {build * 1e3:9.3f} {ev * 1e6:13.1f} {base * 1e6:17.1f} {base / ev:7.2f} "
              f"{ev_vec * 1e6:23.2f} {diff:14.2e}")


if __name__ == "__main__":
    main()
