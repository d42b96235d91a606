"""``relaynav query --db DB_DIR --start IMG --goal IMG [--json]``: the relay chain between two images."""

from __future__ import annotations

import argparse
import json

from relaynav.cli.common import K_SOURCE_HELP

DESCRIPTION = """\
Find a chain of relay images of an image database from a start image to a goal image:
each image is matched with the database images it retrieves and localized through
their stored poses (the database is localized once, on its first query), the path of
least composed error (a per-link constant plus 1/n_inliers per link) over the links
that pass the chain check joins them. Prints each link (inliers, RMS errors) and the
chain's error. Start = goal (the same view) needs no chain; when no consistent chain
exists the command says why and exits with status 2."""

EPILOG = """\
examples:
  relaynav query --db DB_DIR --start now.png --goal wanted.png
  relaynav query --db DB_DIR --start now.png --goal wanted.png --json
  relaynav query --db DB_DIR --start now.png --goal wanted.png --k-source user"""


def register(subparsers) -> None:
    p = subparsers.add_parser("query", help="find a chain of relay images from a start image to a goal image",
                              description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--db", required=True, metavar="DB_DIR", help="the image database (relaynav build-db)")
    p.add_argument("--start", required=True, metavar="IMG", help="start (current) image, PNG/JPEG")
    p.add_argument("--goal", required=True, metavar="IMG", help="goal (desired) image, PNG/JPEG")
    p.add_argument("--candidates", type=int, default=10, help="retrieved images verified per query image (default 10)")
    p.add_argument("--direct", action="store_true",
                   help="also try to match start and goal directly (one more verification): a direct link "
                        "then competes with the chains")
    p.add_argument("--link-cost", type=float, default=None, metavar="C",
                   help="per-link constant of the link cost C + 1/n_inliers (default "
                        "relaynav.database.localization.DEFAULT_LINK_COST, 0.01; 0: 1/n_inliers alone)")
    p.add_argument("--json", action="store_true", help="print the chain as JSON")
    p.add_argument("--k-source", choices=["auto", "db", "user"], default="auto", help=K_SOURCE_HELP)
    p.set_defaults(func=run)


def run(args) -> int:
    from relaynav.database import ImageDatabase, read_image

    start, goal = read_image(args.start, "start image"), read_image(args.goal, "goal image")
    with ImageDatabase.open(args.db) as db:
        from relaynav.database.calibrate import resolve_intrinsics

        # "user": the K stored with the database's camera for the start image's size.
        K = resolve_intrinsics(args.k_source, db.default_K((start.shape[1], start.shape[0])), args.db).K
        from relaynav.database.localization import DEFAULT_LINK_COST

        cost = DEFAULT_LINK_COST if args.link_cost is None else args.link_cost
        # a refusal (no consistent chain) is a DatabaseError: exit status 2 with its message
        chain = db.query(start, goal, n_candidates=args.candidates, K=K, allow_direct=args.direct, hop_cost=cost)
    if args.json:
        print(json.dumps(chain.to_dict(), indent=1))
        return 0
    if chain.same_view:
        print(f"no chain: {chain.message}; nothing to move")
        return 0
    print(f"chain of {chain.n_links} link(s), {chain.n_links - 1} relay image(s), cost {chain.path_cost:.4f}")
    for i, (iid, path) in enumerate(zip(chain.image_ids, chain.image_paths)):
        label = "start" if i == 0 else "goal" if i == chain.n_links else f"id {iid}"
        shown = args.start if i == 0 else args.goal if i == chain.n_links else path
        line = f"  I_{i:<2} {label:<8} {shown}"
        if i > 0:
            line += (f"   link {i}: {chain.n_inliers[i - 1]} inliers, DLT rms {chain.link_rms_px[i - 1]:.2f} px,"
                     f" chain-rebuilt rms {chain.chain_rms_px[i - 1]:.2f} px")
        print(line)
    print(f"worst link {chain.worst_link_inliers} inliers; composed chain error "
          f"{chain.chain_error_px:.2f} px; det H_i {[round(float(d), 3) for d in chain.det_composed]}")
    return 0
