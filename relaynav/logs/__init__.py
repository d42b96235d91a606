"""MCAP run logs: write a servo run for Foxglove, read it back, recover, review.

- :class:`RunLogWriter` (``relaynav.logs.writer``): one run -> one MCAP file, JSON
  messages with Foxglove's schemas (topics in :mod:`relaynav.logs.schemas`).
- :func:`read_run_log` -> :class:`RunLog`, :func:`repair_log` (``relaynav.logs.reader``):
  intact and truncated files.
- :func:`review_log` (``relaynav.logs.review``) and :func:`write_review_plots`
  (``relaynav.logs.plots``): what ``relaynav review`` prints and draws.
"""

from relaynav.logs.reader import RepairResult, RunLog, TopicInfo, read_run_log, repair_log
from relaynav.logs.review import RunReview, format_review, review_log, review_to_dict
from relaynav.logs.writer import DEFAULT_CHUNK_SIZE, RunLogWriter

__all__ = [
    "DEFAULT_CHUNK_SIZE", "RepairResult", "RunLog", "RunLogWriter", "RunReview", "TopicInfo",
    "format_review", "read_run_log", "repair_log", "review_log", "review_to_dict",
    "write_review_plots",
]


def write_review_plots(log, out_dir, **kw):
    """See :func:`relaynav.logs.plots.write_review_plots` (imports matplotlib lazily)."""
    from relaynav.logs.plots import write_review_plots as _write

    return _write(log, out_dir, **kw)
