"""``relaynav build-db``: build (or resume) an image database.

Two image sources:

- ``--scene NAME``: render a sweep of the scene's sweep region with the free camera
  (``--count`` views of a scrambled Halton sequence seeded by ``--seed`` over aim offsets,
  distance, tilt, tilt azimuth and roll; see :mod:`relaynav.database.sweep`), at
  ``--width`` x ``--height`` (default 320x240);
- ``--images DIR``: the images of a folder in any format OpenCV reads (any size; ``--K fx,fy,cx,cy`` for
  their intrinsics, else a 60 degree vertical fov guess).

Then: features, retrieval index, verification of each image with its ``--top-k``
retrieved images, graph. ``--resume`` continues an interrupted build in ``--out``.

``--workers N`` computes the stages (features, retrieval, pair verification) on a local
Dask cluster of N single-threaded processes, ``--scheduler ADDRESS`` on an existing one
(:mod:`relaynav.database.distributed`; needs ``pip install "relaynav[dask]"``); this
process still renders the sweep and alone writes the database, which is the same as
without them. ``--resume`` works with either.
"""

from __future__ import annotations

import sys

from relaynav.cli.common import parse_intrinsics
from relaynav.errors import InputError


DESCRIPTION = """\
Build (or resume) an image database. Two image sources:

  --scene NAME   render a sweep of the scene's sweep region with a free camera: --count
                 views spread over aim offsets, distance, tilt, tilt azimuth and roll
                 (a scrambled Halton sequence seeded by --seed), at --width x --height
  --images DIR   the images of a folder (PNG, JPEG, PGM/PPM, TIFF, BMP, WebP: any format
                 OpenCV reads), any size (--K fx,fy,cx,cy for their intrinsics, else a
                 60 degree vertical field of view is assumed); the database keeps a PNG
                 copy of each under its own name in OUT/images/

Then: the features of each image, a retrieval index, the verification of each image
with its --top-k retrieved images (a collineation with at least --min-inliers
inliers), and the graph of verified pairs. --resume continues an interrupted build.

--workers N computes the stages on a local Dask cluster of N single-threaded processes,
--scheduler ADDRESS on an existing one (pip install "relaynav[dask]"); this process
still renders the sweep and alone writes the database, which comes out the same."""

EPILOG = """\
examples:
  relaynav build-db --scene poster-wall --out db/poster          # 300 views
  relaynav build-db --scene poster-wall --count 50 --out db/small --quiet
  relaynav build-db --images my_photos/ --K 1000,1000,640,360 --out db/photos
  relaynav build-db --scene poster-wall --out db/poster --resume  # after an interruption
  relaynav build-db --scene relief-blocks --out db/blocks --workers 2"""


def register(subparsers) -> None:
    import argparse

    p = subparsers.add_parser("build-db", help="build an image database (sweep of a scene or a folder of images)",
                              description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--scene", help="render a sweep of this scene: a built-in name (poster-wall, relief-blocks) or a scene file")
    src.add_argument("--images", metavar="DIR", help="index the images of DIR instead (any format OpenCV reads; copies keep their names)")
    p.add_argument("--out", required=True, metavar="DB_DIR", help="database directory to create")
    p.add_argument("--count", type=int, default=300, help="sweep views to render (default 300)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sweep (default 0)")
    p.add_argument("--width", type=int, default=320, help="sweep render width, px (default 320)")
    p.add_argument("--height", type=int, default=240, help="sweep render height, px (default 240)")
    p.add_argument("--top-k", type=int, default=8, help="retrieved images verified per image (default 8)")
    p.add_argument("--min-inliers", type=int, default=30, help="inliers for a graph edge (default 30)")
    p.add_argument("--max-keypoints", type=int, default=800, help="Harris budget per image (default 800)")
    p.add_argument("--semi-local", action="store_true", help="semi-local constraints in retrieval votes")
    p.add_argument("--K", metavar="FX,FY,CX,CY", help="intrinsics of the --images camera, px")
    p.add_argument("--resume", action="store_true", help="continue an interrupted build in --out")
    p.add_argument("--quiet", action="store_true",
                   help="no progress bars (they are shown only when standard error is a terminal)")
    dist = p.add_mutually_exclusive_group()
    dist.add_argument("--workers", type=int, metavar="N",
                      help="compute the stages on a local Dask cluster of N processes (needs relaynav[dask])")
    dist.add_argument("--scheduler", metavar="ADDRESS",
                      help="compute the stages on the Dask cluster at ADDRESS, e.g. tcp://host:8786")
    p.add_argument("--image-transport", choices=("auto", "bytes", "path"), default="auto",
                   help="how images reach the workers: PNG bytes, or paths on shared storage (folder "
                        "sources only); auto: paths for --images with --workers, bytes otherwise")
    p.set_defaults(func=run)


def run(args) -> int:
    from relaynav.database import BuildConfig, FolderSource, IndexConfig, SweepSource, build_database
    from relaynav.features import FeatureConfig, MatchConfig

    if args.count < 1 or args.top_k < 1:
        raise InputError(f"--count and --top-k must be >= 1, got {args.count}, {args.top_k}")
    progress = not args.quiet and sys.stderr.isatty()
    distributed = args.workers is not None or args.scheduler is not None
    if distributed:
        from relaynav.database.distributed import build_database_distributed, import_distributed

        if args.workers is not None and args.workers < 1:
            raise InputError(f"--workers must be >= 1, got {args.workers}")
        import_distributed()  # fail before rendering anything if Dask is missing
    elif args.image_transport != "auto":
        raise InputError("--image-transport needs --workers or --scheduler")
    config = BuildConfig(feature=FeatureConfig(max_keypoints=args.max_keypoints),
                         match=MatchConfig(min_inliers=args.min_inliers),
                         index=IndexConfig(semi_local=args.semi_local), top_k=args.top_k)
    if args.scene:
        source = SweepSource(args.scene, count=args.count, seed=args.seed, width=args.width, height=args.height)
    else:
        source = FolderSource(args.images, K=None if args.K is None else parse_intrinsics(args.K))
    if distributed:
        rep = build_database_distributed(source, args.out, config, resume=args.resume, progress=progress,
                                         workers=args.workers, scheduler=args.scheduler,
                                         image_transport=args.image_transport)
        print(f"dask: {rep.n_workers} workers; worker compute: images {rep.image_task_s:.1f} s, "
              f"retrieval {rep.retrieval_task_s:.1f} s, pairs {rep.pair_task_s:.1f} s")
    else:
        rep = build_database(source, args.out, config, resume=args.resume, progress=progress)
    print(f"database {rep.db_dir}: {rep.n_images} images ({rep.n_images_added} added), "
          f"{rep.n_pairs_tried} pairs tried ({rep.n_pairs_added} in this run), {rep.n_pairs_verified} verified, "
          f"{rep.n_edges} graph edges")
    if not args.scene:
        print(f"images: PNG copies under your file names in {rep.db_dir / 'images'} (a non-PNG file's "
              f"copy is NAME.EXT.png); the originals in {args.images} are untouched")
    print(f"time: images {rep.time_images_s:.1f} s, index {rep.time_index_s:.1f} s, "
          f"pairs {rep.time_pairs_s:.1f} s, total {rep.time_total_s:.1f} s")
    return 0
