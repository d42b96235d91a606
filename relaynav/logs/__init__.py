"""MCAP run logs: write a servo run for Foxglove, read it back, recover, review.

- :class:`RunLogWriter` (``relaynav.logs.writer``): one run -> one MCAP file and, if
  asked, a live Foxglove WebSocket server, through the Foxglove SDK: well-known Foxglove
  messages and relaynav's JSON topics (see :mod:`relaynav.logs.schemas`), stamped with
  the wall-clock start of the run plus the simulated time.
- :func:`read_run_log` -> :class:`RunLog`, :func:`repair_log` (``relaynav.logs.reader``):
  intact and truncated files, of every log format relaynav wrote;
  :func:`read_messages` decodes every message (protobuf with the schema in the file).
- :func:`review_log` (``relaynav.logs.review``) and :func:`write_review_plots`
  (``relaynav.logs.plots``): what ``relaynav review`` prints and draws.
"""

from relaynav.logs.reader import (LoggedMessage, RepairResult, RunLog, TopicInfo, read_messages,
                                  read_run_log, repair_log)
from relaynav.logs.review import RunReview, format_review, review_log, review_to_dict
from relaynav.logs.writer import DEFAULT_CHUNK_SIZE, RunLogWriter

__all__ = [
    "DEFAULT_CHUNK_SIZE", "LoggedMessage", "RepairResult", "RunLog", "RunLogWriter", "RunReview", "TopicInfo",
    "format_review", "read_messages", "read_run_log", "repair_log", "review_log", "review_to_dict",
    "write_review_plots",
]


def write_review_plots(log, out_dir, **kw):
    """See :func:`relaynav.logs.plots.write_review_plots` (imports matplotlib lazily)."""
    from relaynav.logs.plots import write_review_plots as _write

    return _write(log, out_dir, **kw)
