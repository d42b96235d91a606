"""Harris points, Schmid–Mohr local invariants, Mahalanobis matching, homography verification.

Public API::

    extract_features(image, config=FeatureConfig(), whitening=None) -> Features
    match_features(fa, fb, config=MatchConfig()) -> PairMatch
    match_images(img_a, img_b, config=MatchConfig(), feature_config=FeatureConfig()) -> PairMatch
    local_jet(image, points_px, sigma) -> (n, 10); invariants_from_jet(jet) -> (n, 9)
    Whitening(mean, W), estimate_whitening(vectors, differences), default_whitening()

Pixel convention: ``(u, v)`` = (column, row), centre of the top-left pixel at (0, 0).
"""

from relaynav.features.extract import (
    FeatureConfig,
    Features,
    extract_features,
    extract_raw_features,
)
from relaynav.features.image import check_image
from relaynav.features.invariants import (
    JET_NAMES,
    invariants_from_jet,
    local_jet,
    photometric_invariants,
    scale_normalize_jet,
)
from relaynav.features.matching import (
    MatchConfig,
    PairMatch,
    candidate_matches,
    match_features,
    match_images,
    project_points,
    verify_homography,
)
from relaynav.features.whitening import Whitening, default_whitening, estimate_whitening

__all__ = [
    "FeatureConfig", "Features", "extract_features", "extract_raw_features", "check_image",
    "JET_NAMES", "invariants_from_jet", "local_jet", "photometric_invariants", "scale_normalize_jet",
    "MatchConfig", "PairMatch", "candidate_matches", "match_features", "match_images",
    "project_points", "verify_homography",
    "Whitening", "default_whitening", "estimate_whitening",
]
