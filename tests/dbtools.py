"""Helpers of the database tests (not a test module)."""

import sqlite3

from relaynav.database.schema import TABLES


def dump_database(db_dir) -> dict:
    """Every row of every table of ``db_dir/database.sqlite`` (by first column), and the
    schema's ``user_version``: two databases are the same if their dumps are equal."""
    conn = sqlite3.connect(str(db_dir / "database.sqlite"))
    try:
        return {t: conn.execute(f"SELECT * FROM {t} ORDER BY 1").fetchall() for t in TABLES} | {
            "user_version": conn.execute("PRAGMA user_version").fetchall()}
    finally:
        conn.close()
