"""The image database: workspace sweep, retrieval index, pairwise matches, relay queries.

Public API::

    build_database(source, out_dir, config=BuildConfig(), resume=False) -> BuildReport
    SweepSource(scene, count, seed, width, height) / FolderSource(folder, K=None)
    ImageDatabase.open(db_dir) -> ImageDatabase  (context manager)
        .query(start_image, goal_image, n_candidates=10, K=None) -> RelayChain
        .localize(features) -> [(image_id, PairMatch)]
    database_info(db_dir) -> DatabaseInfo; check_database(db_dir) -> [problems]
    InvertedIndex, Vocabulary, default_vocabulary, merge_top (retrieval, the default);
    RetrievalIndex (kd-tree voting, schema-1 databases), IndexConfig; compose_relay_chain

Storage: ``DB_DIR/database.sqlite`` (schema in :mod:`relaynav.database.schema`,
documented in ``docs/database-schema.md``) and ``DB_DIR/images/*.png``.
"""

from relaynav.database.build import BuildConfig, BuildReport, build_database, candidate_pairs
from relaynav.database.chain import RelayChain, compose_relay_chain
from relaynav.database.check import DatabaseInfo, check_database, database_info
from relaynav.database.index import (
    IndexConfig, InvertedIndex, RetrievalIndex, Vocabulary, default_vocabulary, merge_top,
)
from relaynav.database.query import ImageDatabase, read_image
from relaynav.database.sources import FolderSource, SweepSource
from relaynav.database.schema import (
    SCHEMA_VERSION, array_to_blob, blob_to_array, image_ids_from_pair_id, pair_id_from_image_ids,
)
from relaynav.database.store import DatabaseStore, ImageRecord, TwoViewGeometry
from relaynav.database.sweep import sweep_parameters, sweep_poses

__all__ = [
    "BuildConfig", "BuildReport", "FolderSource", "SweepSource", "build_database", "candidate_pairs",
    "RelayChain", "compose_relay_chain", "DatabaseInfo", "check_database", "database_info",
    "IndexConfig", "InvertedIndex", "RetrievalIndex", "Vocabulary", "default_vocabulary", "merge_top", "ImageDatabase", "read_image",
    "SCHEMA_VERSION", "array_to_blob", "blob_to_array", "image_ids_from_pair_id", "pair_id_from_image_ids",
    "DatabaseStore", "ImageRecord", "TwoViewGeometry", "sweep_parameters", "sweep_poses",
]
