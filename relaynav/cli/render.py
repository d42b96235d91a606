"""``relaynav render``: the camera image of a scene at a pose, with the pose in the file."""

from __future__ import annotations

import argparse

from relaynav.cli.common import parse_size
from relaynav.errors import InputError

DESCRIPTION = """\
Render what the simulated camera sees at a pose of a scene and write it as an image
(PNG, JPEG, PGM, PPM, TIFF, BMP, WebP... by the file's suffix). The pose is the camera's
optical frame in the world (x right, y down, z forward): position in metres and rotation
vector theta*u in degrees. The file records that pose, the scene and the camera (a PNG
text chunk; other formats a sidecar IMG.pose.json), so that `relaynav run --goal-image
IMG` knows where the goal is and reports pose errors. --robot renders with the xArm6 in
the scene, its flange moved to the pose (refused if it cannot reach it)."""

EPILOG = """\
examples:
  relaynav render --scene poster-wall --pose 0.36 0 0.451 127.28 -127.28 0 --out goal.png
  relaynav render --pose 0.38 0.05 0.47 127.28 -127.28 0 --size 320x240 --robot --out view.jpg
  # render a goal, then servo to it from a start pose in the world
  relaynav render --size 320x240 --out goal.png      # the home view
  relaynav run --goal-image goal.png --start-pose 0.38 0.02 0.47 127.28 -127.28 0 --robot free"""


def register(sub) -> None:
    p = sub.add_parser("render", help="write the camera image of a scene at a pose (the pose recorded in the file)",
                       description=DESCRIPTION, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default="poster-wall",
                   help="built-in scene name (poster-wall, relief-blocks) or the path of a scene TOML file")
    p.add_argument("--pose", type=float, nargs=6, metavar=("X", "Y", "Z", "RX", "RY", "RZ"),
                   help="camera pose in the world: m and rotation vector in deg (default: the scene's home view)")
    p.add_argument("--robot", action="store_true",
                   help="put the xArm6 in the scene and move its camera to the pose (default: a free camera)")
    p.add_argument("--size", metavar="WxH", help="image size, e.g. 640x480 (default: the scene's)")
    p.add_argument("--renderer", choices=["auto", "egl", "tiny"], default="auto",
                   help="egl: PyBullet's hardware OpenGL renderer; tiny: its software TinyRenderer; "
                        "auto (default): egl when it loads, else tiny")
    p.add_argument("--out", required=True, metavar="IMG", help="image file to write (its suffix picks the format)")
    p.set_defaults(func=run)


def render_image(scene: str, T_world_cam=None, *, robot: bool = False, size=None, renderer: str = "auto"):
    """``(rgb (H, W, 3) uint8, pose_info dict)``: the render and what the file records."""
    import numpy as np

    from relaynav.geometry.rotations import rotvec_from_matrix
    from relaynav.sim.simulator import Simulator

    width, height = size if size else (None, None)
    with Simulator(scene, robot="xarm6" if robot else "free", renderer=renderer, width=width,
                   height=height) as sim:
        T = sim.scene.T_world_home_cam.copy() if T_world_cam is None else np.asarray(T_world_cam, float)
        sim.set_camera_pose(T)
        frame = sim.render()
        T = np.asarray(frame.T_world_cam, float)
        info = {"writer": "relaynav render", "scene": sim.scene.name, "T_world_cam": T.tolist(),
                "pose": [*T[:3, 3].tolist(), *np.degrees(rotvec_from_matrix(T[:3, :3])).tolist()],
                "K": np.asarray(sim.K, float).tolist(), "width": sim.width, "height": sim.height,
                "renderer": sim.renderer_name, "robot": "xarm6" if robot else "free"}
        return frame.rgb, info


def run(args) -> int:
    from relaynav.image_files import write_image
    from relaynav.tasks.config import pose_from_6

    size = parse_size(args.size) if args.size else None
    T = pose_from_6(args.pose, "--pose") if args.pose else None
    if not args.out.strip():
        raise InputError("--out must name an image file")
    rgb, info = render_image(args.scene, T, robot=args.robot, size=size, renderer=args.renderer)
    written = write_image(args.out, rgb, info)
    x, y, z, rx, ry, rz = info["pose"]
    print(f"wrote {written[0]} ({info['width']}x{info['height']}, scene {info['scene']}, "
          f"{info['renderer']} renderer) at pose {x:.4f} {y:.4f} {z:.4f} {rx:.3f} {ry:.3f} {rz:.3f}")
    print("pose recorded in " + (str(written[1]) if len(written) > 1 else "the PNG's text chunk "
                                 "'relaynav.pose'"))
    return 0
