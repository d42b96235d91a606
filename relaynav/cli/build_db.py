"""``relaynav build-db``: build (or resume) an image database.

Two image sources:

- ``--scene NAME``: render a sweep of the scene's sweep region with the free camera
  (``--count`` views of a scrambled Halton sequence seeded by ``--seed`` over aim offsets,
  distance, tilt, tilt azimuth and roll; see :mod:`relaynav.database.sweep`), at
  ``--width`` x ``--height`` (default 320x240);
- ``--images DIR``: the images of a folder in any format OpenCV reads (any size; ``--K fx,fy,cx,cy`` for
  their intrinsics, else a 60 degree vertical fov guess).

Then: features, retrieval index, verification of each image with its ``--top-k``
retrieved images, graph. ``--resume`` continues an interrupted build in ``--out`` with
the settings it stored (options given again must agree with them), ``--overwrite``
replaces a database (finished or not); without either an existing database is never
touched. Unreadable files of ``--images`` are skipped with a warning (``--strict``: an
error). Ctrl-C leaves a valid, resumable database and exits with status 130.

``--workers N`` computes the stages (features, retrieval, pair verification) on a local
Dask cluster of N single-threaded processes, ``--scheduler ADDRESS`` on an existing one
(:mod:`relaynav.database.distributed`; needs ``pip install "relaynav[dask]"``); this
process still renders the sweep and alone writes the database, which is the same as
without them. ``--resume`` works with either.
"""

from __future__ import annotations

import sys

from relaynav.cli.common import parse_intrinsics
from relaynav.errors import DatabaseError, InputError, RelaynavError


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
inliers), and the graph of verified pairs.

--resume continues an interrupted or failed build in --out with the settings it stored
(no other option is needed; one given again must agree with them); --overwrite replaces
the database in --out, finished or not; without either, an existing database is never
touched. Files of --images that cannot be read are skipped with a warning (--strict:
stop instead). Ctrl-C (or a kill) leaves a valid database that --resume continues.

--workers N computes the stages on a local Dask cluster of N single-threaded processes,
--scheduler ADDRESS on an existing one (pip install "relaynav[dask]"); this process
still renders the sweep and alone writes the database, which comes out the same."""

EPILOG = """\
examples:
  relaynav build-db --scene poster-wall --out db/poster          # 300 views
  relaynav build-db --scene poster-wall --count 50 --out db/small --quiet
  relaynav build-db --images my_photos/ --K 1000,1000,640,360 --out db/photos
  relaynav build-db --out db/poster --resume                      # after an interruption
  relaynav build-db --scene poster-wall --count 50 --out db/small --overwrite
  relaynav build-db --scene relief-blocks --out db/blocks --workers 2"""


#: Options stored in the database's settings: (option, attribute, path in the settings, default).
#: Their defaults are applied here, not by argparse, so that a resume knows which were given.
SETTING_OPTIONS = (
    ("--count", "count", ("source", "count"), 300),
    ("--seed", "seed", ("source", "seed"), 0),
    ("--width", "width", ("source", "width"), 320),
    ("--height", "height", ("source", "height"), 240),
    ("--top-k", "top_k", ("build", "top_k"), 8),
    ("--min-inliers", "min_inliers", ("build", "match", "min_inliers"), 30),
    ("--max-keypoints", "max_keypoints", ("build", "feature", "max_keypoints"), 800),
    ("--semi-local", "semi_local", ("build", "index", "semi_local"), False),
)
SWEEP_ONLY = ("--count", "--seed", "--width", "--height")


def register(subparsers) -> None:
    import argparse

    p = subparsers.add_parser("build-db", help="build an image database (sweep of a scene or a folder of images)",
                              description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--scene", help="render a sweep of this scene: a built-in name (poster-wall, relief-blocks) or a scene file")
    src.add_argument("--images", metavar="DIR", help="index the images of DIR instead (any format OpenCV reads; copies keep their names)")
    p.add_argument("--out", required=True, metavar="DB_DIR", help="database directory to create")
    p.add_argument("--count", type=int, help="sweep views to render (default 300)")
    p.add_argument("--seed", type=int, help="seed of the sweep (default 0)")
    p.add_argument("--width", type=int, help="sweep render width, px (default 320)")
    p.add_argument("--height", type=int, help="sweep render height, px (default 240)")
    p.add_argument("--top-k", type=int, help="retrieved images verified per image (default 8)")
    p.add_argument("--min-inliers", type=int, help="inliers for a graph edge (default 30)")
    p.add_argument("--max-keypoints", type=int, help="Harris budget per image (default 800)")
    p.add_argument("--semi-local", action="store_true", default=None,
                   help="semi-local constraints in retrieval votes")
    p.add_argument("--K", metavar="FX,FY,CX,CY",
                   help="intrinsics of the --images camera, px (a --scene sweep's come from the renderer)")
    p.add_argument("--strict", action="store_true",
                   help="stop on an unreadable file of --images (default: skip it with a warning)")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true",
                       help="continue the interrupted or failed build in --out with its stored settings")
    again.add_argument("--overwrite", action="store_true",
                       help="replace the database in --out (finished or not) by a new build")
    p.add_argument("--quiet", action="store_true",
                   help="no progress bars (they are shown only when standard error is a terminal)")
    dist = p.add_mutually_exclusive_group()
    dist.add_argument("--workers", type=int, metavar="N",
                      help="compute the stages on a local Dask cluster of N processes (needs relaynav[dask])")
    dist.add_argument("--scheduler", metavar="ADDRESS",
                      help="compute the stages on the Dask cluster at ADDRESS, e.g. tcp://host:8786")
    p.add_argument("--image-transport", choices=("auto", "bytes", "path"), default="auto",
                   help="how images reach the workers: PNG bytes, or paths on shared storage (folder "
                        "sources only); auto: with --workers, paths for --images and each worker "
                        "rendering its views for --scene; bytes otherwise")
    p.set_defaults(func=run)


def _setting(settings: dict, path: tuple):
    for key in path:
        if not isinstance(settings, dict) or key not in settings:
            return None
        settings = settings[key]
    return settings


def _check_options(args) -> None:
    """Options that do not apply to the source (one meaning per option, nothing ignored)."""
    if args.scene is not None and args.K is not None:
        raise InputError(f"--K does not apply to --scene {args.scene}: a simulated sweep's intrinsics come "
                         "from the renderer (they are stored with each view); --K is for --images")
    if args.images is not None:
        given = [opt for opt, attr, _, _ in SETTING_OPTIONS if opt in SWEEP_ONLY and getattr(args, attr) is not None]
        if given:
            raise InputError(f"{', '.join(given)} {'applies' if len(given) == 1 else 'apply'} to --scene sweeps "
                             f"only, not to --images {args.images}")
    if args.strict and args.scene is not None:
        raise InputError("--strict applies to --images folders only (a sweep renders every view)")
    for opt, attr, _, _ in SETTING_OPTIONS:
        v = getattr(args, attr)
        if isinstance(v, int) and not isinstance(v, bool) and v < (2 if opt == "--count" else 1):
            raise InputError(f"{opt} must be >= {2 if opt == '--count' else 1}, got {v}")


def _resume_sources(args, existing):
    """``(source, config)`` of a resume, from the stored settings; the options given must
    agree with them (else :class:`InputError` naming each option that differs)."""
    import numpy as np

    from relaynav.database import BuildConfig, FolderSource, SweepSource
    from relaynav.database.build import SCHEMA_VERSION

    out, stored = args.out, existing.settings
    if stored.get("schema_version") != SCHEMA_VERSION:
        raise InputError(f"{out} was begun by another relaynav version (database schema "
                         f"{stored.get('schema_version')}, this one writes {SCHEMA_VERSION}): it cannot be "
                         "resumed; pass --overwrite to build it anew")
    kind = _setting(stored, ("source", "kind"))
    diffs = []
    if kind == "sweep":
        if args.images is not None:
            diffs.append(f"--images {args.images} (the database is a sweep of --scene {stored['source']['scene']})")
        if args.K is not None:
            diffs.append("--K (a sweep's intrinsics come from the renderer)")
    elif kind == "folder":
        if args.scene is not None:
            diffs.append(f"--scene {args.scene} (the database is of --images {stored['source']['folder']})")
        for opt in SWEEP_ONLY:
            attr = opt.lstrip("-")
            if getattr(args, attr) is not None:
                diffs.append(f"{opt} (a sweep option; the database is of --images {stored['source']['folder']})")
    else:
        raise InputError(f"{out}: its stored settings name no known image source ({kind!r}); "
                         "pass --overwrite to build it anew")
    for opt, attr, path, _ in SETTING_OPTIONS:
        given, have = getattr(args, attr), _setting(stored, path)
        if given is not None and (kind == "sweep" or opt not in SWEEP_ONLY) and given != have:
            diffs.append(f"{opt} {given} (built with {have})")
    if kind == "sweep":
        # the stored scene file, else the built-in scene of the stored name (or the file given
        # again, for a database begun before scene files were recorded)
        scene = existing.scene_file or (args.scene if args.scene is not None else stored["source"]["scene"])
        source = SweepSource(scene, count=stored["source"]["count"], seed=stored["source"]["seed"],
                             width=stored["source"]["width"], height=stored["source"]["height"])
        if args.scene is not None:
            asked = SweepSource(args.scene, count=2)
            if (asked.scene.name, asked.scene_file) != (stored["source"]["scene"], existing.scene_file
                                                        or asked.scene_file):
                diffs.append(f"--scene {args.scene} (built from {existing.scene_file or stored['source']['scene']})")
    else:
        from pathlib import Path

        folder = stored["source"]["folder"]
        if args.images is not None and Path(args.images).resolve() != Path(folder):
            diffs.append(f"--images {args.images} (built from {folder})")
        K_stored = stored["source"].get("K")
        if args.K is not None:
            K = parse_intrinsics(args.K)
            if K_stored is None or not np.allclose(K, np.array(K_stored), rtol=0, atol=1e-9):
                diffs.append(f"--K {args.K} (built with " +
                             ("the 60-degree field-of-view guess)" if K_stored is None else
                              f"fx,fy,cx,cy {K_stored[0][0]:g},{K_stored[1][1]:g},{K_stored[0][2]:g},"
                              f"{K_stored[1][2]:g})"))
        source = None if diffs else FolderSource(folder, K=None if K_stored is None else np.array(K_stored),
                                                 strict=args.strict)
        if source is not None and len(source) != stored["source"]["count"]:
            raise InputError(f"cannot resume {out}: its image folder {folder} now has {len(source)} readable "
                             f"images, the build began with {stored['source']['count']}; the folder changed "
                             "(restore it to resume, or pass --overwrite to build anew from what it holds now)")
    if diffs:
        if source is not None:
            source.close()
        raise InputError(f"cannot resume {out} with other settings than it was begun with: {'; '.join(diffs)}. "
                         "Leave these options out to resume it as it was begun, or pass --overwrite to "
                         "build it anew with them")
    return source, BuildConfig.from_settings(stored["build"])


def _new_sources(args):
    from relaynav.database import BuildConfig, FolderSource, IndexConfig, SweepSource
    from relaynav.features import FeatureConfig, MatchConfig

    v = {attr: (default if getattr(args, attr) is None else getattr(args, attr))
         for _, attr, _, default in SETTING_OPTIONS}
    config = BuildConfig(feature=FeatureConfig(max_keypoints=v["max_keypoints"]),
                         match=MatchConfig(min_inliers=v["min_inliers"]),
                         index=IndexConfig(semi_local=v["semi_local"]), top_k=v["top_k"])
    if args.scene:
        source = SweepSource(args.scene, count=v["count"], seed=v["seed"], width=v["width"], height=v["height"])
    else:
        from pathlib import Path

        from relaynav.database.schema import IMAGES_DIRNAME

        out, folder = Path(args.out).resolve(), Path(args.images).resolve()
        if out == folder:
            raise InputError(f"--out {args.out} is the image folder itself: the database's {IMAGES_DIRNAME}/ "
                             "would mix your files with its copies; choose a subfolder or another directory")
        if args.overwrite and (folder == out / IMAGES_DIRNAME or out / IMAGES_DIRNAME in folder.parents):
            raise InputError(f"--images {args.images} is inside the {IMAGES_DIRNAME}/ of {args.out}, which "
                             "--overwrite deletes: copy the images elsewhere first")
        source = FolderSource(args.images, K=None if args.K is None else parse_intrinsics(args.K),
                              strict=args.strict)
    return source, config


def _interrupted(out) -> str:
    """What a Ctrl-C left in ``out`` and how to go on."""
    from relaynav.database.build import existing_build

    try:
        existing = existing_build(out)
    except RelaynavError:
        existing = None
    if existing is None or existing.state == "not started":
        return (f"interrupted before the build began; nothing to resume in {out} "
                "(run the command again, with --overwrite if it says the database exists)")
    if existing.state == "complete":
        return f"interrupted after the build finished: {out} is complete"
    return (f"interrupted: {out} keeps the {existing.n_images} images and {existing.n_pairs_tried} pairs "
            f"done so far and stays valid; continue it with `relaynav build-db --out {out} --resume`")


def _failed(exc: RelaynavError, out) -> RelaynavError:
    """``exc`` with what the failed build left in ``out`` and how to go on, when it left
    an unfinished build (one that began)."""
    from relaynav.database.build import existing_build

    try:
        existing = existing_build(out)
    except RelaynavError:
        return exc
    if existing is None or existing.state != "unfinished" or "--overwrite" in str(exc):
        return exc
    msg = (f"{exc}; {out} is left unfinished and valid ({existing.n_images} images so far): remove the "
           f"cause and continue with `relaynav build-db --out {out} --resume`, or start again with --overwrite")
    try:
        return type(exc)(msg)
    except TypeError:
        return DatabaseError(msg)


def run(args) -> int:
    from relaynav.database.build import build_database, existing_build, refuse_existing, remove_database
    from relaynav.database.sources import FolderSource, format_skipped
    from relaynav.database.store import db_file

    _check_options(args)
    progress = not args.quiet and sys.stderr.isatty()
    distributed = args.workers is not None or args.scheduler is not None
    if distributed:
        from relaynav.database.distributed import build_database_distributed, import_distributed

        if args.workers is not None and args.workers < 1:
            raise InputError(f"--workers must be >= 1, got {args.workers}")
        import_distributed()  # fail before rendering anything if Dask is missing
    elif args.image_transport != "auto":
        raise InputError("--image-transport needs --workers or --scheduler")
    try:
        existing = existing_build(args.out)
    except DatabaseError as exc:
        if not args.overwrite:
            raise DatabaseError(f"{exc}; --overwrite replaces it") from None
        existing = None  # unreadable: replaced below all the same
    if args.resume and existing is not None and existing.state == "complete":
        print(f"database {args.out} is already complete ({existing.n_images} images): nothing to resume "
              "(--overwrite builds it anew)")
        return 0
    if args.resume and existing is not None and existing.state == "unfinished":
        source, config = _resume_sources(args, existing)
    elif args.scene is None and args.images is None:
        if args.resume:
            raise InputError(f"nothing to resume in {args.out}: " + (
                "it holds no image database" if existing is None else
                "its build was interrupted before its settings were stored") +
                "; build one with --scene NAME or --images DIR" + ("" if existing is None else " and --overwrite"))
        raise InputError("give the images: --scene NAME (a sweep of a scene) or --images DIR (a folder)")
    else:
        if existing is not None and not args.resume and not args.overwrite:
            refuse_existing(args.out, existing)
        source, config = _new_sources(args)
    if args.overwrite and db_file(args.out).is_file():
        remove_database(args.out)
    skipped = getattr(source, "skipped", ())
    if skipped:
        print(f"warning: skipped {len(skipped)} unreadable file(s) of {source.folder} "
              f"({format_skipped(skipped)}); {len(source)} image(s) used (--strict to stop instead)",
              file=sys.stderr)
    try:
        if distributed:
            rep = build_database_distributed(source, args.out, config, resume=args.resume, progress=progress,
                                             workers=args.workers, scheduler=args.scheduler,
                                             image_transport=args.image_transport)
            print(f"dask: {rep.n_workers} workers; worker compute: images {rep.image_task_s:.1f} s, "
                  f"retrieval {rep.retrieval_task_s:.1f} s, pairs {rep.pair_task_s:.1f} s")
        else:
            rep = build_database(source, args.out, config, resume=args.resume, progress=progress)
    except KeyboardInterrupt:
        print(f"relaynav build-db: {_interrupted(args.out)}", file=sys.stderr)
        return 130
    except RelaynavError as exc:
        raise _failed(exc, args.out) from None
    print(f"database {rep.db_dir}: {rep.n_images} images ({rep.n_images_added} added), "
          f"{rep.n_pairs_tried} pairs tried ({rep.n_pairs_added} in this run), {rep.n_pairs_verified} verified, "
          f"{rep.n_edges} graph edges")
    if isinstance(source, FolderSource):
        print(f"images: PNG copies under your file names in {rep.db_dir / 'images'} (a non-PNG file's "
              f"copy is NAME.EXT.png); the originals in {source.folder} are untouched")
    print(f"time: images {rep.time_images_s:.1f} s, index {rep.time_index_s:.1f} s, "
          f"pairs {rep.time_pairs_s:.1f} s, total {rep.time_total_s:.1f} s")
    return 0
