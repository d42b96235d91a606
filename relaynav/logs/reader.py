"""Read a relaynav run log back into arrays, recovering truncated files.

One linear :class:`mcap.stream_reader.StreamReader` pass reads every record, so a file
whose writer was killed (no summary, no footer, a half-written chunk) gives everything
up to its last complete chunk; :func:`repair_log` rewrites that into a normal indexed
file. Image messages are counted, not decoded.
"""

from __future__ import annotations

import dataclasses

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from relaynav.errors import LogError
from relaynav.logs import schemas as S
from relaynav.metrics import RunMetrics, compute_run_metrics

__all__ = ["TopicInfo", "RunLog", "RepairResult", "LoggedMessage", "read_messages",
           "read_run_log", "repair_log"]

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass(frozen=True)
class TopicInfo:
    """One channel of the log: its topic, schema name, encoding and message count."""

    topic: str
    schema_name: str
    message_encoding: str
    count: int


@dataclass(frozen=True, eq=False)
class RunLog:
    """A run log read back (arrays per step, in step order).

    Attributes
    ----------
    path : Path
    topics : tuple of TopicInfo
    duration_s : float
        Time between the first and the last message (log_time).
    config, versions, run_info, plan_info : dict
        The ``relaynav.config`` / ``versions`` / ``run`` / ``plan`` metadata.
    status : str
        Final status: from ``relaynav.result``, else the last ``/servo/status`` message
        (then the run did not finish: see ``finished``).
    finished : bool
        Whether the writer recorded its final status.
    detail : str
        The final status's detail (e.g. the exception of an ``"error"`` run).
    recovered : bool
        True when the file was truncated or damaged and only part of it could be read.
    recovery_message : str
        What was read, in words (also for intact files).
    logged_metrics : dict or None
        Metrics the writer stored at the end of the run.
    t_s : ndarray, shape (m,)
    T_world_cam : ndarray, shape (m, 4, 4)
    T_world_link6 : ndarray, shape (m, 4, 4) or None
    s_px, s_star_px : ndarray, shape (m, n, 2)
        NaN where lost / none.
    v_cam, w_cam : ndarray, shape (m, 3)
        Camera velocity in the camera frame, m/s and rad/s.
    q, q_norm : ndarray, shape (m, k) or None
    step_status : tuple of str, length m
    K : ndarray, shape (3, 3)
    width, height : int
    T_world_goal : ndarray, shape (4, 4)
    s_goal_px : ndarray, shape (n, 2)
    controller, features : str
    robot : str or None
    joint_names : list of str or None
    planned_T_world_cam : ndarray, shape (p, 4, 4) or None
    planned_s_star_px : ndarray, shape (p, n, 2) or None
    planned_t_s : ndarray, shape (p,) or None
        The run's plan: the last one logged (a run that replanned logs each plan).
    plan_start_s : tuple of float
        When each logged plan took over, s of run time (0.0 for the first plan).
    """

    path: Path
    topics: tuple[TopicInfo, ...]
    duration_s: float
    config: dict
    versions: dict
    run_info: dict
    plan_info: dict
    status: str
    finished: bool
    detail: str
    recovered: bool
    recovery_message: str
    logged_metrics: dict | None
    t_s: np.ndarray
    T_world_cam: np.ndarray
    T_world_link6: np.ndarray | None
    s_px: np.ndarray
    s_star_px: np.ndarray
    v_cam: np.ndarray
    w_cam: np.ndarray
    q: np.ndarray | None
    q_norm: np.ndarray | None
    step_status: tuple[str, ...]
    K: np.ndarray
    width: int
    height: int
    T_world_goal: np.ndarray
    s_goal_px: np.ndarray
    controller: str
    features: str
    robot: str | None
    joint_names: list | None
    planned_T_world_cam: np.ndarray | None = None
    planned_s_star_px: np.ndarray | None = None
    planned_t_s: np.ndarray | None = None
    plan_start_s: tuple = ()  # when each logged plan took over (0.0 for the first; a replan's time)
    s_true_px: np.ndarray | None = None  # (m, n, 2) true positions (simulation), None if not logged
    message_count: int = 0
    extra: dict = field(default_factory=dict)
    calibration: dict | None = None  # the self-calibration on the way (``relaynav.calibration``), or None
    fault_spec: dict | None = None  # the faults injected (``relaynav.faults``), None: a run without
    faults: tuple = ()  # one dict per step of ``/faults`` (a FaultStep), in time order

    @property
    def fault_t_s(self) -> np.ndarray:
        """(f,) times of the ``/faults`` records."""
        return np.array([float(f["t_s"]) for f in self.faults])

    def fault_series(self, key: str) -> np.ndarray:
        """(f,) one field of the ``/faults`` records (NaN where null)."""
        return np.array([np.nan if f.get(key) is None else float(f[key]) for f in self.faults])

    @property
    def steps(self) -> int:
        return int(self.t_s.shape[0])

    def topic(self, name: str) -> TopicInfo | None:
        """The topic ``name``; a topic of the log contract without a message (the SDK
        writes a channel with its first message) has count 0; None for any other."""
        found = next((t for t in self.topics if t.topic == name), None)
        if found is None and name in S.FOXGLOVE_TOPICS:
            return TopicInfo(name, S.FOXGLOVE_TOPICS[name], "protobuf", 0)
        if found is None and name in S.JSON_TOPICS:
            return TopicInfo(name, S.JSON_TOPICS[name]["title"], S.MESSAGE_ENCODING, 0)
        return found

    def compute_metrics(self) -> RunMetrics:
        """Metrics recomputed from the logged arrays (raises InputError if no step)."""
        m = compute_run_metrics(
            self.t_s, self.T_world_cam[:, :3, 3], self.T_world_cam[:, :3, :3],
            self.s_px, self.s_star_px, self.s_goal_px, self.T_world_goal,
            self.width, self.height, self.q_norm, status=self.status,
            controller=self.controller, features=self.features)
        if self.s_true_px is None:
            return m
        from relaynav.metrics import truth_errors

        te = truth_errors(self.s_px, self.s_star_px, self.s_true_px)
        return dataclasses.replace(m, measurement_error_median_px=te.measurement_median_px,
                                   measurement_error_max_px=te.measurement_max_px,
                                   true_tracking_error_median_px=te.tracking_median_px,
                                   true_tracking_error_max_px=te.tracking_max_px)


@dataclass(frozen=True)
class _Scan:
    """Raw result of one linear pass over an MCAP file."""

    header_library: str
    schemas: dict
    channels: dict
    messages: list           # (channel_id, log_time, sequence, data, publish_time)
    metadata: list           # (name, dict)
    attachments: list        # Attachment records
    complete: bool           # footer reached
    error: str               # why the pass stopped early ("" if it did not)
    bytes_read: int
    file_size: int


# --- low level -------------------------------------------------------------------------

def _open_checked(path) -> tuple[Path, int]:
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path}: no such file")
    if path.is_dir():
        raise LogError(f"{path}: is a directory, not an MCAP log")
    size = path.stat().st_size
    if size == 0:
        raise LogError(f"{path}: the file is empty (0 bytes), not an MCAP log")
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        if len(head) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(head):
            raise LogError(f"{path}: truncated to {size} bytes, before the end of the "
                           "MCAP magic: nothing to recover")
        raise LogError(f"{path}: not an MCAP file (it does not start with the MCAP magic "
                       f"bytes; starts with {head!r})")
    return path, size


def _scan(path, *, keep_images: bool = False) -> _Scan:
    """Read every complete record of an MCAP file in one linear pass."""
    from mcap.records import (Attachment, Channel, Footer, Header, Message, Metadata,
                              Schema)
    from mcap.stream_reader import StreamReader

    path, size = _open_checked(path)
    schemas, channels, messages, metadata, attachments = {}, {}, [], [], []
    library, complete, error = "", False, ""
    image_channels: set[int] = set()
    good_offset = 0
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=size + 64)
        try:
            for record in reader.records:
                good_offset = f.tell()
                if isinstance(record, Message):
                    data = record.data
                    if record.channel_id in image_channels and not keep_images:
                        data = b""
                    messages.append((record.channel_id, record.log_time, record.sequence,
                                     data, record.publish_time))
                elif isinstance(record, Channel):
                    channels[record.id] = record
                    schema = schemas.get(record.schema_id)
                    if record.topic == "/camera/image/compressed" or (
                            schema is not None and schema.name == "foxglove.CompressedImage"):
                        image_channels.add(record.id)
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Metadata):
                    metadata.append((record.name, dict(record.metadata)))
                elif isinstance(record, Attachment):
                    attachments.append(record)
                elif isinstance(record, Header):
                    library = record.library
                elif isinstance(record, Footer):
                    complete = True
        except Exception as exc:  # truncated or damaged: keep what was read
            error = _describe_stop(exc, good_offset, size)
    if not complete and not error:
        error = f"the file ends after byte {good_offset} without a footer"
    return _Scan(library, schemas, channels, messages, metadata, attachments, complete,
                 error, good_offset, size)


def _describe_stop(exc: Exception, offset: int, size: int) -> str:
    """Why a linear pass stopped, in words."""
    import struct

    from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
    from mcap.stream_reader import CRCValidationError

    if offset >= size and isinstance(exc, (EndOfFile, struct.error)):
        return (f"the file ends after its last complete record (byte {offset}) without a "
                "footer: the writer stopped before closing it, its open chunk was never "
                "written")
    if isinstance(exc, (EndOfFile, RecordLengthLimitExceeded, struct.error)):
        return f"the file is cut off inside a record starting at byte {offset}"
    if isinstance(exc, CRCValidationError):
        return f"the record at byte {offset} fails its CRC check (cut off or damaged)"
    return f"unreadable record at byte {offset} ({type(exc).__name__}: {exc})"


def _loads(text: str, default=None):
    try:
        return json.loads(text)
    except (TypeError, ValueError):
        return default if default is not None else text


def _array(values, shape_tail=None) -> np.ndarray:
    """Nested lists with None -> float ndarray with NaN."""
    a = np.array(values, dtype=object)
    a = np.where(a == None, np.nan, a).astype(float)  # noqa: E711 (elementwise)
    if shape_tail is not None:
        a = a.reshape((-1,) + tuple(shape_tail))
    return a


def _describe_size(n: int) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} bytes"


# --- public API ------------------------------------------------------------------------

@dataclass(frozen=True)
class LoggedMessage:
    """One message of a log, decoded: JSON and protobuf (well-known Foxglove) alike."""

    topic: str
    schema_name: str
    log_time: int
    data: dict


def read_messages(path, topics=None) -> list[LoggedMessage]:
    """Every message of ``path`` (on ``topics`` if given), decoded, in file order.

    Protobuf messages (the SDK's well-known Foxglove types, log format 2) are decoded
    with the schema stored in the file; JSON messages (every topic of format 1, the
    ``relaynav.*`` topics of format 2) with :func:`json.loads`. A truncated file gives
    the messages of its complete chunks. Raises :class:`LogError` for an unreadable file.
    """
    from relaynav.logs.protobuf import parse_descriptor_set

    wanted = None if topics is None else set(topics)
    scan = _scan(path, keep_images=True)
    parsed: dict[int, object] = {}
    out = []
    for cid, log_time, _seq, data, _pub in scan.messages:
        ch = scan.channels.get(cid)
        if ch is None or (wanted is not None and ch.topic not in wanted):
            continue
        schema = scan.schemas.get(ch.schema_id)
        name = schema.name if schema else ""
        if ch.message_encoding == "protobuf" and schema is not None:
            if schema.id not in parsed:
                parsed[schema.id] = parse_descriptor_set(schema.data)
            msg = parsed[schema.id].decode(name, data)
        elif ch.message_encoding == "json":
            msg = json.loads(data)
        else:
            raise LogError(f"{path}: topic {ch.topic} has message encoding "
                           f"{ch.message_encoding!r}, which relaynav does not decode")
        out.append(LoggedMessage(ch.topic, name, log_time, msg))
    return out


def read_run_log(path) -> RunLog:
    """Read a relaynav run log (intact or truncated) into a :class:`RunLog`.

    Raises
    ------
    LogError
        If the file is missing or empty, is not MCAP, or is an MCAP file that relaynav
        did not write (no relaynav metadata and no ``/servo/step`` topic); the message
        names the file and the problem.
    """
    scan = _scan(path)
    path = Path(path)
    topics_by_channel = {cid: ch.topic for cid, ch in scan.channels.items()}
    meta: dict[str, dict] = {}
    for name, data in scan.metadata:
        meta.setdefault(name, {}).update(data)
    has_step_topic = "/servo/step" in topics_by_channel.values()
    if S.META_RUN not in meta:
        found = sorted(set(topics_by_channel.values()))
        what = (f"topics found: {', '.join(found)}" if found else "no topic recovered")
        if scan.complete or found:
            raise LogError(f"{path}: an MCAP file, but not a relaynav run log (no "
                           f"'{S.META_RUN}' metadata; {what}; written by "
                           f"{scan.header_library or 'an unknown program'!r})")
        raise LogError(f"{path}: truncated before any relaynav record could be read "
                       f"({scan.error})")
    run = meta[S.META_RUN]

    counts: dict[int, int] = {}
    for cid, *_ in scan.messages:
        counts[cid] = counts.get(cid, 0) + 1
    topics = []
    for cid, ch in sorted(scan.channels.items()):
        schema = scan.schemas.get(ch.schema_id)
        topics.append(TopicInfo(ch.topic, schema.name if schema else "",
                                ch.message_encoding, counts.get(cid, 0)))
    times = [m[1] for m in scan.messages]
    duration_s = (max(times) - min(times)) / 1e9 if times else 0.0

    # Steps: one /servo/step message each, a complete record of the step.
    step_ids = {cid for cid, t in topics_by_channel.items() if t == "/servo/step"}
    status_ids = {cid for cid, t in topics_by_channel.items() if t == "/servo/status"}
    fault_ids = {cid for cid, t in topics_by_channel.items() if t == "/faults"}
    steps, last_status, last_detail, faults = [], None, "", []
    for cid, _t, _seq, data, _pub in scan.messages:
        if cid in step_ids:
            steps.append(json.loads(data))
        elif cid in fault_ids:
            faults.append(json.loads(data))
        elif cid in status_ids:
            msg = json.loads(data)
            last_status, last_detail = msg.get("status"), msg.get("detail", "")

    K = np.array(_loads(run.get("K", "null")), dtype=float)
    s_goal_px = _array(_loads(run.get("s_goal_px", "[]")), (2,))
    n = s_goal_px.shape[0]
    m = len(steps)
    if m:
        t_s = np.array([st["t_s"] for st in steps], dtype=float)
        T_world_cam = _array([st["T_world_cam"] for st in steps], (4, 4))
        link6 = [st.get("T_world_link6") for st in steps]
        T_world_link6 = (None if any(x is None for x in link6) else _array(link6, (4, 4)))
        s_px = _array([st["s_px"] for st in steps], (n, 2))
        s_star_px = _array([st["s_star_px"] for st in steps], (n, 2))
        trues = [st.get("s_true_px") for st in steps]
        s_true_px = None if any(x is None for x in trues) else _array(trues, (n, 2))
        v_cam = _array([st["v_cam"] for st in steps], (3,))
        w_cam = _array([st["w_cam"] for st in steps], (3,))
        qs = [st.get("q") for st in steps]
        q = None if any(x is None for x in qs) else _array(qs).reshape(m, -1)
        qns = [st.get("q_norm") for st in steps]
        q_norm = None if any(x is None for x in qns) else _array(qns).reshape(m, -1)
    else:
        t_s = np.zeros(0)
        T_world_cam = np.zeros((0, 4, 4))
        T_world_link6 = None
        s_px = s_star_px = np.zeros((0, n, 2))
        s_true_px = None
        v_cam = w_cam = np.zeros((0, 3))
        q = q_norm = None
    step_status = tuple(str(st.get("status", "")) for st in steps)

    result = meta.get(S.META_RESULT)
    if result is not None:
        status, finished = result.get("status", "unknown"), True
        detail = result.get("detail", "")
        logged_metrics = _loads(result["metrics"]) if "metrics" in result else None
    else:
        finished, logged_metrics = False, None
        status = last_status or (step_status[-1] if step_status else "unknown")
        detail = last_detail

    planned_T = planned_s = planned_t = None
    plan_start = []
    for att in scan.attachments:  # in the order written: the last plan is the run's plan
        if att.name == S.ATTACHMENT_PLAN:
            doc = json.loads(att.data)
            plan_start.append(float(doc.get("t_start_s") or 0.0))
            planned_T = planned_s = planned_t = None
            planned_T = _array(doc["T_world_cam"], (4, 4))
            if doc.get("s_star_px") is not None:
                planned_s = _array(doc["s_star_px"], (n, 2))
            if doc.get("t_s") is not None:
                planned_t = _array(doc["t_s"])

    recovered = not scan.complete
    if recovered:
        recovery_message = (
            f"recovered a truncated log: read {_describe_size(scan.bytes_read)} of "
            f"{_describe_size(scan.file_size)}, {len(scan.messages)} messages, {m} steps "
            f"up to t = {t_s[-1] if m else 0.0:.3f} s; {scan.error}"
            + ("" if scan.bytes_read >= scan.file_size else
               ": that record and anything after it are lost") + "; "
            + ("the run did not record its final status" if result is None else
               "the run's final status was recorded"))
    else:
        recovery_message = (f"complete log: {len(scan.messages)} messages, {m} steps, "
                            "footer and summary present")
        repair = meta.get(S.META_RECOVERY)
        if repair is not None:
            recovery_message += (f"; repaired from a truncated {repair.get('source', '?')} "
                                 f"({repair.get('stopped_at', '')})")

    width = int(run.get("width", 0))
    height = int(run.get("height", 0))
    return RunLog(
        path=path, topics=tuple(topics), duration_s=duration_s,
        config={k: _loads(v) for k, v in meta.get(S.META_CONFIG, {}).items()},
        versions=dict(meta.get(S.META_VERSIONS, {})),
        run_info={k: _loads(v) for k, v in run.items()},
        plan_info={k: _loads(v) for k, v in meta.get(S.META_PLAN, {}).items()},
        status=str(status), finished=finished, detail=str(detail),
        recovered=recovered, recovery_message=recovery_message,
        logged_metrics=logged_metrics,
        t_s=t_s, T_world_cam=T_world_cam, T_world_link6=T_world_link6,
        s_px=s_px, s_star_px=s_star_px, s_true_px=s_true_px, v_cam=v_cam, w_cam=w_cam, q=q, q_norm=q_norm,
        step_status=step_status, K=K, width=width, height=height,
        T_world_goal=np.array(_loads(run.get("T_world_goal", "null")), dtype=float),
        s_goal_px=s_goal_px, controller=str(run.get("controller", "")),
        features=str(run.get("features", "")), robot=_loads(run.get("robot", "null")),
        joint_names=_loads(run.get("joint_names", "null")),
        planned_T_world_cam=planned_T, planned_s_star_px=planned_s, planned_t_s=planned_t,
        plan_start_s=tuple(plan_start),
        message_count=len(scan.messages),
        fault_spec=({k: _loads(v) for k, v in meta[S.META_FAULTS].items()} if S.META_FAULTS in meta else None),
        calibration=({k: _loads(v) for k, v in meta[S.META_CALIBRATION].items()}
                     if S.META_CALIBRATION in meta else None),
        faults=tuple(sorted(faults, key=lambda f: float(f.get("t_s", 0.0)))),
        extra={"library": scan.header_library, "has_step_topic": has_step_topic},
    )


@dataclass(frozen=True)
class RepairResult:
    """What :func:`repair_log` wrote."""

    in_path: Path
    out_path: Path
    messages: int
    metadata: int
    attachments: int
    was_complete: bool
    message: str


def repair_log(in_path, out_path) -> RepairResult:
    """Rewrite every recoverable record of ``in_path`` into a normal indexed MCAP file.

    Works on any MCAP file (relaynav's or not). Schemas, channels, messages (in their
    original order and times), metadata and attachments are copied; a truncated input
    gets an extra ``relaynav.recovery`` metadata record saying what was lost.

    Raises
    ------
    LogError
        If the input is missing, empty or not MCAP, or the output is the input.
    """
    from mcap.writer import CompressionType, Writer

    in_path, out_path = Path(in_path), Path(out_path)
    scan = _scan(in_path, keep_images=True)
    if out_path.exists() and out_path.resolve() == in_path.resolve():
        raise LogError(f"{out_path}: the repaired log must not overwrite its input")
    try:
        f = open(out_path, "wb")
    except OSError as exc:
        raise LogError(f"cannot write {out_path}: {exc.strerror or exc}") from exc
    with f:
        writer = Writer(f, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
        writer.start(profile="", library=scan.header_library or "relaynav repair_log")
        schema_ids, channel_ids = {}, {}
        for sid, schema in sorted(scan.schemas.items()):
            schema_ids[sid] = writer.register_schema(schema.name, schema.encoding, schema.data)
        for cid, ch in sorted(scan.channels.items()):
            channel_ids[cid] = writer.register_channel(
                ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0),
                dict(ch.metadata))
        for name, data in scan.metadata:
            writer.add_metadata(name, data)
        for att in scan.attachments:
            writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type,
                                  att.data)
        kept = 0
        for cid, log_time, seq, data, publish_time in scan.messages:
            if cid in channel_ids:
                writer.add_message(channel_ids[cid], log_time, data, publish_time, seq)
                kept += 1
        if not scan.complete:
            writer.add_metadata(S.META_RECOVERY, {
                "source": str(in_path), "source_bytes": str(scan.file_size),
                "bytes_read": str(scan.bytes_read), "messages": str(kept),
                "stopped_at": scan.error})
        writer.finish()
    state = "complete" if scan.complete else f"truncated ({scan.error})"
    message = (f"wrote {out_path}: {kept} messages, {len(scan.metadata)} metadata records "
               f"and {len(scan.attachments)} attachment(s) from {in_path} ({state})")
    return RepairResult(in_path, out_path, kept, len(scan.metadata), len(scan.attachments),
                        scan.complete, message)

