"""The recorder node (``recorder``): every suite topic into one MCAP file (rosbag2 layout).

Run it like the other nodes, before them, and stop it with SIGINT (or SIGTERM)::

    python -m bsr_ros.recorder --ros-args -r __ns:=/bsr -p record.path:=runs/square1 \\
        [--params-file config/sim.yaml] [-p use_sim_time:=true]

It prints ``recorder: ready`` once every subscription exists.

Output (``record.path`` = a directory that must not exist yet, or be empty)
    ``<path>/<name>_0.mcap`` and ``<path>/metadata.yaml``, the layout of ``ros2 bag record -s
    mcap`` (rosbag2 format version 9), so ``ros2 bag info <path>`` / ``ros2 bag play <path>``
    and the Python ``rosbags`` reader open the directory and Foxglove opens the ``.mcap``.
    The MCAP file has the ``ros2`` profile; one schema per message type with encoding
    ``ros2msg`` (the ``.msg`` text of the type followed by its dependencies, as rosbag2 writes
    it) and one channel per topic (fully qualified name, message encoding ``cdr``, channel
    metadata ``offered_qos_profiles`` and ``topic_type_hash``). Messages are the bytes as they
    came over DDS (a raw subscription: exactly what :func:`rclpy.serialization.serialize_message`
    gives for the received message, without a decode/encode round trip); ``log_time`` = the
    node clock at receipt (sim time under ``use_sim_time``, like rosbag2), ``publish_time`` =
    the DDS source timestamp (system clock of the publisher). A metadata record ``bsr_run``
    (written first) carries ``record.label``, ``record.trajectory``, ``record.duration_s`` and
    the model, limits and thruster parameters the recorder was given, for :mod:`bsr_ros.report`.

Topics (:data:`SUITE_TOPICS`, relative to the node namespace)
    every topic of DESIGN.md's table; ``camera/image_raw`` only with ``record.camera_images``
    (about 7 MB/s uncompressed at 20 Hz, 740x500 mono). Subscriptions are reliable with a
    deep history (``record.queue_depth``); the latched references are transient-local.

Writing
    Callbacks only queue ``(channel, log time, publish time, bytes)``; one thread writes. The
    queue is bounded by ``record.max_queue_mb``: beyond it a message is dropped and counted
    (never a blocking callback). Chunks (``record.chunk_size_bytes``, compression
    ``record.compression``) are closed and flushed to the file at least every
    ``record.flush_period_s`` (with ``fsync`` when ``record.fsync``), and ``metadata.yaml`` is
    rewritten with the counts then, so a recorder killed with SIGKILL leaves a file whose
    complete chunks -- everything but the last ``flush_period_s`` -- :func:`read_recording`
    reads (no footer needed) and :func:`repair_recording` turns into a complete one. SIGINT /
    SIGTERM drain the queue and write the summary and footer.

Publishes
    ``/diagnostics`` every ``record.diagnostics_period_s`` (steady clock): messages written,
    bytes, dropped, queued, chunks; level ERROR once writing failed (the node then exits 1).

Everything except :func:`main` and the node class imports without rclpy.
"""

from __future__ import annotations

import io
import json
import os
import queue
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from bsr_model.config import ConfigError, Param, validate
from bsr_model.params import MODEL_PARAMS
from bsr_thrusters.geometry import THRUSTER_PARAMS

__all__ = [
    "METADATA_NAME",
    "NODE_NAME",
    "RECORDER_MODULE",
    "RECORDER_PARAMS",
    "SUITE_TOPICS",
    "McapBagWriter",
    "RecordedMessage",
    "RecorderSettings",
    "Recording",
    "RecordingError",
    "TopicSpec",
    "full_topic",
    "main",
    "mcap_file_of",
    "message_definition",
    "node_class",
    "qos_profiles_yaml",
    "read_recording",
    "repair_recording",
    "type_name_of",
]

#: Module to run as the recorder node (``python -m bsr_ros.recorder --ros-args ...``).
RECORDER_MODULE = "bsr_ros.recorder"
#: SCHED_FIFO priority of the recorder's DDS threads unless ``BSR_RT_PRIO_DDS`` says
#: otherwise: above the launcher's loop plan (:func:`bsr_ros.procs.loop_rt_plan`, 10-13 by
#: default)
RECORDER_DDS_PRIO = 90
NODE_NAME = "recorder"
#: Name of the MCAP metadata record with the run's description.
METADATA_NAME = "bsr_run"
_SEPARATOR = "=" * 80
_MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecordingError(RuntimeError):
    """A recording cannot be written or read (the message names the file and the problem)."""


@dataclass(frozen=True)
class TopicSpec:
    """One recorded topic.

    Attributes
    ----------
    name : str
        Topic relative to the node namespace (``"odom"``) or absolute (``"/clock"``).
    type_name : str
        ROS type, ``"pkg/msg/Type"``.
    latched : bool
        Reliable, transient-local, keep-last 1 (the references).
    optional : str
        Name of the boolean parameter that enables it ('' = always recorded).
    """

    name: str
    type_name: str
    latched: bool = False
    optional: str = ""


#: Every topic of the DESIGN.md table, in that order.
SUITE_TOPICS: tuple[TopicSpec, ...] = (
    TopicSpec("reference/trajectory", "trajectory_msgs/msg/MultiDOFJointTrajectory", True),
    TopicSpec("reference/path", "nav_msgs/msg/Path", True),
    TopicSpec("odom", "nav_msgs/msg/Odometry"),
    TopicSpec("cmd/wrench", "geometry_msgs/msg/WrenchStamped"),
    TopicSpec("thrusters/command", "sensor_msgs/msg/JointState"),
    TopicSpec("thrusters/pwm", "std_msgs/msg/UInt16MultiArray"),
    TopicSpec("thrusters/wrench_applied", "geometry_msgs/msg/WrenchStamped"),
    TopicSpec("imu/data", "sensor_msgs/msg/Imu"),
    TopicSpec("camera/image_raw", "sensor_msgs/msg/Image", optional="record.camera_images"),
    TopicSpec("camera/camera_info", "sensor_msgs/msg/CameraInfo"),
    TopicSpec("localization/camera_fix", "geometry_msgs/msg/PoseWithCovarianceStamped"),
    TopicSpec("sim/ground_truth", "nav_msgs/msg/Odometry"),
    TopicSpec("controller/predicted_path", "nav_msgs/msg/Path"),
    TopicSpec("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"),
    TopicSpec("/clock", "rosgraph_msgs/msg/Clock"),
)

#: Parameters of the recorder (besides the shared model, limits and thruster parameters, which
#: it declares too so that the recording carries them).
RECORDER_PARAMS: tuple[Param, ...] = (
    Param("record.path", None, "output directory (rosbag2 layout: <path>/<name>_0.mcap + "
          "metadata.yaml); must not exist or be empty (required)", kind="str"),
    Param("record.camera_images", False, "also record camera/image_raw (about 7 MB/s "
          "uncompressed at 20 Hz)", kind="bool"),
    Param("record.compression", "zstd", "MCAP chunk compression", kind="str",
          choices=("zstd", "lz4", "none")),
    Param("record.chunk_size_bytes", 1 << 20, "a chunk is closed once it holds this many "
          "uncompressed bytes [B]", kind="int", lo=4096, hi=1 << 28),
    Param("record.flush_period_s", 0.25, "chunks are closed and written to the file at least "
          "this often: the most a killed recorder loses [s]", lo=0.02, hi=10.0),
    Param("record.fsync", True, "fsync the file after each periodic flush (survives a power "
          "cut, not only a killed process)", kind="bool"),
    Param("record.queue_depth", 1000, "history depth of every (non-latched) subscription",
          kind="int", lo=1, hi=100000),
    Param("record.max_queue_mb", 256.0, "messages waiting for the writer beyond this many "
          "megabytes are dropped and counted [MB]", lo=1.0, hi=16384.0),
    Param("record.diagnostics_period_s", 1.0, "period of the /diagnostics status (steady "
          "clock) [s]", lo=0.05, hi=60.0),
    Param("record.label", "", "free text naming the run in reports ('' = the directory name)",
          kind="str"),
    Param("record.trajectory", "", "reference trajectory name, for reports ('' = unknown)",
          kind="str"),
    Param("record.duration_s", 0.0, "tracked run length after the reference start, for "
          "reports [s] (0 = the reference's duration)", lo=0.0, hi=86400.0),
)


@dataclass(frozen=True)
class RecorderSettings:
    """Frozen recorder settings (meanings: :data:`RECORDER_PARAMS`).

    Attributes
    ----------
    path : str
        Output directory.
    camera_images : bool
    compression : {"zstd", "lz4", "none"}
    chunk_size_bytes : int
        [B]
    flush_period_s : float
        [s]
    fsync : bool
    queue_depth : int
    max_queue_mb : float
        [MB]
    diagnostics_period_s : float
        [s]
    label, trajectory : str
    duration_s : float
        [s], 0 = unknown.
    """

    path: str
    camera_images: bool = False
    compression: str = "zstd"
    chunk_size_bytes: int = 1 << 20
    flush_period_s: float = 0.25
    fsync: bool = True
    queue_depth: int = 1000
    max_queue_mb: float = 256.0
    diagnostics_period_s: float = 1.0
    label: str = ""
    trajectory: str = ""
    duration_s: float = 0.0

    def __post_init__(self) -> None:
        validate(RECORDER_PARAMS, {f"record.{k}": v for k, v in self.__dict__.items()},
                 where="RecorderSettings")
        if not self.path.strip():
            raise ConfigError("parameter 'record.path' must name an output directory")

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> RecorderSettings:
        """Build from dotted names (``record.*``); other keys are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith("record.")}
        checked = validate(RECORDER_PARAMS, mine, where=where)
        return cls(**{k[len("record."):]: v for k, v in checked.items()})

    def topics(self) -> tuple[TopicSpec, ...]:
        """The topics this configuration records."""
        return tuple(t for t in SUITE_TOPICS
                     if not t.optional or getattr(self, t.optional.split(".", 1)[1]))


# ---------------------------------------------------------------------------- schemas
def type_name_of(msg_class: type) -> str:
    """``"pkg/msg/Type"`` of a generated ROS 2 Python message class."""
    pkg = msg_class.__module__.split(".", 1)[0]
    return f"{pkg}/msg/{msg_class.__name__}"


def _nested_classes(msg_class: type) -> list[type]:
    """The message classes of ``msg_class``'s fields (arrays and sequences unpacked)."""
    import importlib

    out = []
    for slot in getattr(msg_class, "SLOT_TYPES", ()):
        t = getattr(slot, "value_type", slot)
        if hasattr(t, "namespaces") and hasattr(t, "name"):
            module = importlib.import_module(".".join(t.namespaces))
            out.append(getattr(module, t.name))
    return out


def _share_dirs() -> list[Path]:
    dirs = [Path(p) / "share" for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
            if p]
    dirs.append(Path(sys.prefix) / "share")
    return dirs


def _msg_file(type_name: str, suffix: str) -> Path | None:
    pkg, _, name = type_name.split("/")
    for d in _share_dirs():
        f = d / pkg / "msg" / f"{name}{suffix}"
        if f.is_file():
            return f
    return None


_IDL_TO_MSG = {"boolean": "bool", "octet": "byte", "float": "float32", "double": "float64",
               "long double": "float64"}


def _msg_field_type(idl: str) -> str:
    """A field type of ``get_fields_and_field_types()`` in ``.msg`` syntax."""
    if idl.startswith("sequence<") and idl.endswith(">"):
        inner = idl[len("sequence<"):-1]
        if "," in inner:
            base, bound = (s.strip() for s in inner.rsplit(",", 1))
            return f"{_msg_field_type(base)}[<={bound}]"
        return f"{_msg_field_type(inner)}[]"
    if idl.endswith("]") and "[" in idl:
        base, dim = idl[:-1].split("[", 1)
        return f"{_msg_field_type(base)}[{dim}]"
    for s in ("string", "wstring"):
        if idl.startswith(f"{s}<") and idl.endswith(">"):
            return f"{s}<={idl[len(s) + 1:-1]}"
    return _IDL_TO_MSG.get(idl, idl)


def _generated_msg_text(msg_class: type) -> str:
    """A ``.msg`` text from the class's introspection (fields only: no comments, constants
    or defaults), for installs without the ``.msg`` files."""
    return "\n".join(f"{_msg_field_type(t)} {n}"
                     for n, t in msg_class.get_fields_and_field_types().items()) + "\n"


def message_definition(msg_class: type, *, use_files: bool = True) -> str:
    """The ``ros2msg`` schema text of a message type, as rosbag2 writes it.

    The type's ``.msg`` text, then for each type it depends on (depth first, each once) a line
    of 80 ``=``, ``MSG: pkg/Type`` and that type's text. The ``.msg`` files are searched under
    ``share/<pkg>/msg/`` of ``AMENT_PREFIX_PATH`` and of this Python's prefix (where the PyPI
    wheels put them); a type without one gets a text built from its field list.

    Parameters
    ----------
    msg_class : type
        Generated ROS 2 message class, e.g. ``nav_msgs.msg.Odometry``.
    use_files : bool
        Read the ``.msg`` files (``False``: always build from the field lists).
    """
    order: list[type] = []
    seen: set[str] = set()

    def visit(cls: type) -> None:
        for dep in _nested_classes(cls):
            name = type_name_of(dep)
            if name not in seen:
                seen.add(name)
                order.append(dep)
                visit(dep)

    seen.add(type_name_of(msg_class))
    visit(msg_class)

    def text(cls: type) -> str:
        f = _msg_file(type_name_of(cls), ".msg") if use_files else None
        body = f.read_text() if f is not None else _generated_msg_text(cls)
        return body if body.endswith("\n") else body + "\n"

    parts = [text(msg_class)]
    for dep in order:
        pkg, _, name = type_name_of(dep).split("/")
        parts.append(f"{_SEPARATOR}\nMSG: {pkg}/{name}\n{text(dep)}")
    return "".join(parts)


def _type_hash(type_name: str) -> str:
    """The type's ``RIHS01_...`` hash from its installed ``.json`` description ('' if none)."""
    f = _msg_file(type_name, ".json")
    if f is None:
        return ""
    try:
        doc = json.loads(f.read_text())
        for h in doc.get("type_hashes", ()):
            if h.get("type_name") == type_name:
                return str(h.get("hash_string", ""))
    except (OSError, ValueError, AttributeError):
        return ""
    return ""


def _qos_dicts(spec: TopicSpec, depth: int) -> list[dict[str, Any]]:
    inf = {"sec": 2147483647, "nsec": 4294967295}  # rmw's "infinite" duration
    return [{
        "history": "keep_last",
        "depth": 1 if spec.latched else int(depth),
        "reliability": "reliable",
        "durability": "transient_local" if spec.latched else "volatile",
        "deadline": dict(inf), "lifespan": dict(inf),
        "liveliness": "automatic", "liveliness_lease_duration": dict(inf),
        "avoid_ros_namespace_conventions": False,
    }]


def qos_profiles_yaml(spec: TopicSpec, depth: int = 5) -> str:
    """``offered_qos_profiles`` of a topic (rosbag2 v9 YAML): the contract's QoS
    (:mod:`bsr_ros.qos`), which ``ros2 bag play`` then offers (latched topics stay latched)."""
    return yaml.safe_dump(_qos_dicts(spec, depth), sort_keys=False)


def full_topic(spec: TopicSpec, namespace: str) -> str:
    """Fully qualified topic name of ``spec`` in ``namespace``."""
    if spec.name.startswith("/"):
        return spec.name
    ns = namespace.rstrip("/")
    return f"{ns}/{spec.name}"


# ---------------------------------------------------------------------------- writing
@dataclass
class _Channel:
    id: int
    topic: str
    type_name: str
    qos: list[dict[str, Any]]
    type_hash: str
    count: int = 0


class McapBagWriter:
    """Writes one MCAP file in a rosbag2 directory from a queue, on its own thread (ROS-free).

    Usage::

        w = McapBagWriter(Path("runs/a"), settings, metadata={"label": "a"})
        cid = w.add_topic("/bsr/odom", "nav_msgs/msg/Odometry", schema_text, qos_dicts)
        w.start()
        w.put(cid, log_time_ns, publish_time_ns, cdr_bytes)   # from any thread, never blocks
        w.close()                                             # drain, summary, footer

    Parameters
    ----------
    directory : Path
        Output directory (created; must not exist or be empty).
    settings : RecorderSettings
        Chunking, compression, flush period, queue bound.
    metadata : mapping of str to str, optional
        Written as the MCAP metadata record :data:`METADATA_NAME` before any message.

    Raises
    ------
    RecordingError
        The directory exists and is not empty, or cannot be created.
    """

    def __init__(self, directory: Path, settings: RecorderSettings,
                 metadata: Mapping[str, str] | None = None) -> None:
        from mcap.writer import CompressionType

        self.directory = Path(directory)
        if self.directory.exists() and (not self.directory.is_dir()
                                        or any(self.directory.iterdir())):
            raise RecordingError(f"output '{self.directory}' exists and is not an empty "
                                 "directory")
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordingError(f"cannot create '{self.directory}': {exc}") from exc
        self.settings = settings
        self.file = self.directory / f"{self.directory.name}_0.mcap"
        self._compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                             "none": CompressionType.NONE}[settings.compression]
        self._metadata = {str(k): str(v) for k, v in (metadata or {}).items()}
        self._channels: dict[int, _Channel] = {}
        self._schemas: dict[str, str] = {}
        self._queue: queue.SimpleQueue[tuple[int, int, int, bytes] | None] = queue.SimpleQueue()
        self._queued_bytes = 0
        self._max_bytes = int(settings.max_queue_mb * 1e6)
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._started = False
        self._closed = False
        self.error: str | None = None
        self.dropped = 0
        self.messages = 0
        self.chunks = 0
        self.bytes_written = 0
        self._messages_flushed = -1
        self.start_ns: int | None = None
        self.end_ns: int | None = None

    # -------------------------------------------------------------- setup
    def add_topic(self, topic: str, type_name: str, schema_text: str,
                  qos: list[dict[str, Any]] | None = None, type_hash: str = "") -> int:
        """Register a topic (before :meth:`start`); returns its channel id."""
        if self._started:
            raise RuntimeError("add_topic() after start()")
        self._schemas.setdefault(type_name, schema_text)
        cid = len(self._channels) + 1
        self._channels[cid] = _Channel(cid, topic, type_name, list(qos or []), type_hash)
        return cid

    def start(self, threaded: bool = True) -> None:
        """Open the file, write header, metadata, schemas and channels, start the thread.

        With ``threaded=False`` there is no thread: :meth:`put` writes at once (and may
        block), for offline use such as :func:`repair_recording`.
        """
        from mcap.writer import Writer

        try:
            self._fh = open(self.file, "xb")  # noqa: SIM115 - owned by the writer thread
        except OSError as exc:
            raise RecordingError(f"cannot create '{self.file}': {exc}") from exc
        w = Writer(self._fh, chunk_size=self.settings.chunk_size_bytes,
                   compression=self._compression)
        from importlib.metadata import version

        w.start(profile="ros2", library=f"bsr_ros.recorder (mcap {version('mcap')})")
        if self._metadata:
            w.add_metadata(METADATA_NAME, self._metadata)
        schema_ids = {name: w.register_schema(name, "ros2msg", text.encode())
                      for name, text in self._schemas.items()}
        for cid, ch in self._channels.items():
            meta = {"offered_qos_profiles": yaml.safe_dump(ch.qos, sort_keys=False)}
            if ch.type_hash:
                meta["topic_type_hash"] = ch.type_hash
            got = w.register_channel(ch.topic, "cdr", schema_ids[ch.type_name], meta)
            if got != cid:  # pragma: no cover - mcap numbers channels 1, 2, ...
                raise RuntimeError(f"mcap gave channel id {got}, expected {cid}")
        self._writer = w
        self._flush(force_meta=True)
        self._started = True
        if threaded:
            self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
            self._thread.start()

    # -------------------------------------------------------------- producer side
    def put(self, channel_id: int, log_time_ns: int, publish_time_ns: int, data: bytes) -> bool:
        """Queue one serialized message (any thread, never blocks).

        Returns
        -------
        bool
            ``False`` if it was dropped (queue over ``record.max_queue_mb``, closed, failed).
        """
        n = len(data)
        if self._started and self._thread is None:  # unthreaded: write here
            if self._closed:
                self.dropped += 1
                return False
            self._queued_bytes += n
            self._write(channel_id, int(log_time_ns), int(publish_time_ns), bytes(data))
            return True
        with self._lock:
            if self._closed or self.error is not None or self._queued_bytes + n > self._max_bytes:
                self.dropped += 1
                return False
            self._queued_bytes += n
        self._queue.put((channel_id, int(log_time_ns), int(publish_time_ns), bytes(data)))
        return True

    @property
    def queued_bytes(self) -> int:
        """Bytes waiting for the writer thread."""
        return self._queued_bytes

    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return {ch.topic: ch.count for ch in self._channels.values()}

    # -------------------------------------------------------------- writer thread
    def _run(self) -> None:
        period = self.settings.flush_period_s
        next_flush = time.monotonic() + period
        try:
            while True:
                timeout = max(0.0, next_flush - time.monotonic())
                try:
                    item = self._queue.get(timeout=timeout)
                except queue.Empty:
                    item = ()  # type: ignore[assignment]
                if item is None:
                    break
                if item:
                    self._write(*item)
                    # keep writing what is queued before looking at the clock again
                    while time.monotonic() < next_flush:
                        try:
                            item = self._queue.get_nowait()
                        except queue.Empty:
                            break
                        if item is None:
                            self._drain_and_finish()
                            return
                        self._write(*item)
                if time.monotonic() >= next_flush:
                    self._flush()
                    next_flush = time.monotonic() + period
            self._drain_and_finish()
        except Exception as exc:  # disk full, permissions, ... : stop accepting, report
            with self._lock:
                self.error = f"{type(exc).__name__}: {exc}"

    def _write(self, cid: int, log_ns: int, pub_ns: int, data: bytes) -> None:
        ch = self._channels[cid]
        self._writer.add_message(cid, log_ns, data, pub_ns, sequence=ch.count & 0xFFFFFFFF)
        ch.count += 1
        self.messages += 1
        self.start_ns = log_ns if self.start_ns is None else min(self.start_ns, log_ns)
        self.end_ns = log_ns if self.end_ns is None else max(self.end_ns, log_ns)
        with self._lock:
            self._queued_bytes -= len(data)

    def _flush(self, force_meta: bool = False) -> None:
        self._writer.flush()
        if self.settings.fsync:
            os.fsync(self._fh.fileno())
        self.bytes_written = self._fh.tell()
        self.chunks = self._chunk_count()
        if force_meta or self.messages != self._messages_flushed:
            self._write_metadata_yaml()
        self._messages_flushed = self.messages

    def _chunk_count(self) -> int:
        stats = getattr(self._writer, "_Writer__statistics", None)
        return int(getattr(stats, "chunk_count", 0)) if stats is not None else 0

    def _drain_and_finish(self) -> None:
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item:
                self._write(*item)
        self._writer.finish()
        self._fh.flush()
        if self.settings.fsync:
            os.fsync(self._fh.fileno())
        self.bytes_written = self._fh.tell()
        self._fh.close()
        self._write_metadata_yaml()

    def close(self, timeout: float = 30.0) -> None:
        """Stop accepting, write everything queued, the summary and the footer (idempotent).

        Raises
        ------
        RecordingError
            If writing failed (the message says why) or did not end within ``timeout`` [s].
        """
        with self._lock:
            already = self._closed
            self._closed = True
        if not already and self._started and self._thread is None:
            self._drain_and_finish()
        if not already and self._thread is not None:
            self._queue.put(None)
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise RecordingError(f"writing '{self.file}' did not finish within {timeout} s")
        if self.error is not None:
            raise RecordingError(f"writing '{self.file}' failed: {self.error}")

    # -------------------------------------------------------------- metadata.yaml
    def bag_metadata(self) -> dict[str, Any]:
        """The rosbag2 ``metadata.yaml`` content (format version 9) for what is written."""
        start = self.start_ns or 0
        dur = (self.end_ns - start) if self.end_ns is not None else 0
        topics = [{
            "topic_metadata": {
                "name": ch.topic, "type": ch.type_name, "serialization_format": "cdr",
                "offered_qos_profiles": ch.qos, "type_description_hash": ch.type_hash},
            "message_count": ch.count} for ch in self._channels.values()]
        compression = "" if self.settings.compression == "none" else self.settings.compression
        return {"rosbag2_bagfile_information": {
            "version": 9,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": dur},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self.messages,
            "topics_with_message_count": topics,
            # chunk compression is inside the MCAP file, as rosbag2's storage presets do it
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.file.name],
            "files": [{"path": self.file.name,
                       "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": dur},
                       "message_count": self.messages}],
            "custom_data": {"bsr.chunk_compression": compression or "none"},
            "ros_distro": os.environ.get("ROS_DISTRO", "jazzy"),
        }}

    def _write_metadata_yaml(self) -> None:
        path = self.directory / "metadata.yaml"
        tmp = path.with_suffix(".yaml.tmp")
        tmp.write_text(yaml.safe_dump(self.bag_metadata(), sort_keys=False))
        tmp.replace(path)


# ---------------------------------------------------------------------------- reading
@dataclass
class RecordedMessage:
    """One message of a recording.

    Attributes
    ----------
    topic : str
        Fully qualified topic.
    type_name : str
        ``pkg/msg/Type``.
    log_time_ns, publish_time_ns : int
        MCAP times [ns] (node clock at receipt; publisher's DDS source timestamp).
    data : bytes
        CDR bytes.
    message : Any
        Decoded message (attribute access like the ROS class), or ``None`` if not decoded.
    """

    topic: str
    type_name: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    message: Any = None


@dataclass
class Recording:
    """What :func:`read_recording` found, in file order.

    Attributes
    ----------
    file : Path
        The MCAP file read.
    messages : list of RecordedMessage
    metadata : dict
        MCAP metadata records by name.
    topics : dict
        Every channel's topic -> type name (also those without messages).
    channel_metadata : dict
        Topic -> the channel's metadata (``offered_qos_profiles``, ``topic_type_hash``).
    schemas : dict
        Type name -> schema text (``ros2msg``).
    complete : bool
        Whether the file ends with a footer (``False``: a killed recorder's file).
    valid_bytes : int
        Bytes of complete records read.
    """

    file: Path
    messages: list[RecordedMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    topics: dict[str, str] = field(default_factory=dict)
    channel_metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)
    complete: bool = False
    valid_bytes: int = 0

    def on(self, topic: str) -> list[RecordedMessage]:
        """Messages of one topic, in file order."""
        return [m for m in self.messages if m.topic == topic]

    def counts(self) -> dict[str, int]:
        """Messages per topic (every channel listed)."""
        out = dict.fromkeys(self.topics, 0)
        for m in self.messages:
            out[m.topic] = out.get(m.topic, 0) + 1
        return out


def mcap_file_of(path: str | Path) -> Path:
    """The MCAP file of a recording: ``path`` itself, or the one ``.mcap`` in a directory.

    Raises
    ------
    RecordingError
        Nothing there, or a directory with no or several ``.mcap`` files.
    """
    p = Path(path)
    if p.is_file():
        return p
    if p.is_dir():
        files = sorted(p.glob("*.mcap"))
        if len(files) == 1:
            return files[0]
        if not files:
            raise RecordingError(f"recording '{p}' holds no .mcap file")
        raise RecordingError(f"recording '{p}' holds {len(files)} .mcap files; name one")
    raise RecordingError(f"recording '{p}' does not exist")


def _complete_prefix(fh: Any, size: int) -> tuple[int, bool]:
    """Length of the leading complete MCAP records (with the closing magic after a footer)
    and whether a footer ends them."""
    import struct

    fh.seek(0)
    if fh.read(8) != _MCAP_MAGIC:
        raise RecordingError("not an MCAP file (bad magic)")
    pos = 8
    while pos + 9 <= size:
        fh.seek(pos)
        op, length = struct.unpack("<BQ", fh.read(9))
        end = pos + 9 + length
        if end > size:
            break
        pos = end
        if op == 0x02:  # footer
            complete = pos + 8 <= size
            return (pos + 8 if complete else pos), complete
    return pos, False


class _Prefix(io.RawIOBase):
    """The first ``limit`` bytes of a file, as a readable stream."""

    def __init__(self, fh: Any, limit: int) -> None:
        self._fh, self._left = fh, limit
        fh.seek(0)

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        n = min(len(b), self._left)
        if n <= 0:
            return 0
        data = self._fh.read(n)
        b[: len(data)] = data
        self._left -= len(data)
        return len(data)


def read_recording(path: str | Path, decode: Sequence[str] | None = (),
                   skip_decode: Sequence[str] = ()) -> Recording:
    """Read a recording in file order, also one whose writer was killed (no footer).

    Only complete records are read: a chunk cut off by a kill is left out, everything before
    it is there.

    Parameters
    ----------
    path : str or Path
        A recording directory or an ``.mcap`` file.
    decode : sequence of str or None
        Topics whose messages are decoded (with ``mcap_ros2``, from the schemas in the file:
        no ROS installation needed); ``None`` decodes every topic but ``skip_decode``.
    skip_decode : sequence of str
        Topics never decoded (e.g. images).

    Raises
    ------
    RecordingError
        Not a recording, or not an MCAP file.
    """
    from mcap.exceptions import EndOfFile
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap_ros2.decoder import DecoderFactory

    file = mcap_file_of(path)
    rec = Recording(file)
    factory = DecoderFactory()
    schemas: dict[int, Schema] = {}
    channels: dict[int, tuple[str, str, Any]] = {}  # id -> (topic, type, decoder or None)
    skipped = set(skip_decode)

    def wants(topic: str) -> bool:
        return topic not in skipped and (decode is None or topic in decode)

    with open(file, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        try:
            valid, rec.complete = _complete_prefix(fh, size)
        except RecordingError as exc:
            raise RecordingError(f"'{file}': {exc}") from exc
        rec.valid_bytes = valid
        reader = StreamReader(io.BufferedReader(_Prefix(fh, valid)))
        try:
            for r in reader.records:
                if isinstance(r, Message):
                    topic, type_name, dec = channels.get(r.channel_id, ("", "", None))
                    if topic:
                        rec.messages.append(RecordedMessage(
                            topic, type_name, r.log_time, r.publish_time, bytes(r.data),
                            dec(r.data) if dec is not None else None))
                elif isinstance(r, Schema):
                    schemas[r.id] = r
                    rec.schemas.setdefault(r.name, r.data.decode())
                elif isinstance(r, Channel):
                    schema = schemas.get(r.schema_id)
                    type_name = schema.name if schema is not None else ""
                    dec = (factory.decoder_for(r.message_encoding, schema)
                           if wants(r.topic) else None)
                    channels[r.id] = (r.topic, type_name, dec)
                    rec.topics.setdefault(r.topic, type_name)
                    rec.channel_metadata.setdefault(r.topic, dict(r.metadata))
                elif isinstance(r, Metadata):
                    rec.metadata[r.name] = dict(r.metadata)
        except EndOfFile:
            pass  # no footer: every complete record has been read
    return rec


def repair_recording(src: str | Path, dst: str | Path) -> Path:
    """Write the readable part of a (killed) recording as a complete rosbag2 directory.

    Parameters
    ----------
    src : str or Path
        Recording directory or ``.mcap`` file (with or without footer).
    dst : str or Path
        New directory (must not exist or be empty).

    Returns
    -------
    Path
        The new ``.mcap`` file (with summary, footer and ``metadata.yaml``).
    """
    rec = read_recording(src, decode=[])
    w = McapBagWriter(Path(dst), RecorderSettings(path=str(dst), fsync=False),
                      metadata=rec.metadata.get(METADATA_NAME, {}))
    ids = {}
    for topic, type_name in rec.topics.items():
        meta = rec.channel_metadata.get(topic, {})
        qos = yaml.safe_load(meta.get("offered_qos_profiles", "") or "[]") or []
        ids[topic] = w.add_topic(topic, type_name, rec.schemas.get(type_name, ""), qos,
                                 meta.get("topic_type_hash", ""))
    w.start(threaded=False)
    for m in rec.messages:
        w.put(ids[m.topic], m.log_time_ns, m.publish_time_ns, m.data)
    w.close()
    return w.file


# ---------------------------------------------------------------------------- node
_NODE_CLASS: type | None = None


def node_class() -> type:
    """The ``recorder`` node class (imports rclpy; built once)."""
    global _NODE_CLASS
    if _NODE_CLASS is not None:
        return _NODE_CLASS
    import importlib

    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.clock import Clock, ClockType
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from .convert import make_diagnostic_array, make_diagnostic_status
    from .node_main import NodeExit
    from .params import declare_and_validate
    from .qos import diagnostics_qos

    class RecorderNode(Node):
        """The ``recorder`` node (see :mod:`bsr_ros.recorder`)."""

        NODE_NAME = NODE_NAME

        def __init__(self, **kwargs: Any) -> None:
            super().__init__(NODE_NAME, **kwargs)
            values = declare_and_validate(self, RECORDER_PARAMS + MODEL_PARAMS
                                          + THRUSTER_PARAMS)
            self.settings = s = RecorderSettings.from_flat(values)
            directory = Path(s.path).expanduser().resolve()
            run_meta = {
                "label": s.label or directory.name,
                "trajectory": s.trajectory,
                "duration_s": repr(float(s.duration_s)),
                "namespace": self.get_namespace(),
                "use_sim_time": json.dumps(bool(self.get_parameter("use_sim_time").value)),
                "started_wall_ns": str(time.time_ns()),
                "params": json.dumps({k: list(v) if isinstance(v, tuple) else v
                                      for k, v in values.items()}),
            }
            try:
                self.writer = McapBagWriter(directory, s, metadata=run_meta)
            except RecordingError as exc:
                raise ConfigError(f"parameter 'record.path': {exc}") from exc
            subs = []
            for spec in s.topics():
                pkg, _, name = spec.type_name.split("/")
                cls = getattr(importlib.import_module(f"{pkg}.msg"), name)
                topic = full_topic(spec, self.get_namespace())
                cid = self.writer.add_topic(topic, spec.type_name, message_definition(cls),
                                            _qos_dicts(spec, 5), _type_hash(spec.type_name))
                subs.append((spec, cls, topic, cid))
            self.writer.start()
            clock = self.get_clock()
            for spec, cls, topic, cid in subs:
                qos = QoSProfile(
                    history=HistoryPolicy.KEEP_LAST,
                    depth=1 if spec.latched else s.queue_depth,
                    reliability=ReliabilityPolicy.RELIABLE,
                    durability=(DurabilityPolicy.TRANSIENT_LOCAL if spec.latched
                                else DurabilityPolicy.VOLATILE))
                self.create_subscription(cls, topic, self._callback(cid, clock), qos, raw=True)
            self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics",
                                                   diagnostics_qos())
            self.create_timer(s.diagnostics_period_s, self._publish_diagnostics,
                              clock=Clock(clock_type=ClockType.STEADY_TIME))
            self._make_status = make_diagnostic_status
            self._make_array = make_diagnostic_array
            self._node_exit = NodeExit
            self.get_logger().info(
                f"recording {len(subs)} topics into {self.writer.file} "
                f"(compression {s.compression}, flush every {s.flush_period_s} s)")

        def _callback(self, cid: int, clock: Any) -> Any:
            put = self.writer.put

            def on_message(data: bytes, info: Any) -> None:
                src = info.get("source_timestamp") if isinstance(info, dict) else None
                put(cid, clock.now().nanoseconds, int(src or 0), data)

            return on_message

        def _publish_diagnostics(self) -> None:
            w = self.writer
            level, message = "OK", "recording"
            if w.error is not None:
                level, message = "ERROR", f"writing failed: {w.error}"
            elif w.dropped:
                level, message = "WARN", f"{w.dropped} messages dropped (writer behind)"
            st = self._make_status(self.get_fully_qualified_name(), level, message, {
                "file": str(w.file), "messages": w.messages, "bytes_written": w.bytes_written,
                "dropped": w.dropped, "queued_bytes": w.queued_bytes, "chunks": w.chunks},
                hardware_id="bsr_recorder")
            self._pub_diag.publish(self._make_array(self.get_clock().now(), [st]))
            if w.error is not None:
                raise self._node_exit(1, f"recording '{w.file}' failed: {w.error}")

        def destroy_node(self) -> None:
            # stop the subscriptions first, then drain the queue and write the footer
            super().destroy_node()
            w = self.writer
            try:
                w.close()
            except RecordingError as exc:
                print(f"{NODE_NAME}: {exc}", file=sys.stderr, flush=True)
            else:
                print(f"{NODE_NAME}: wrote {w.messages} messages ({w.bytes_written} bytes, "
                      f"{w.dropped} dropped) to {w.file}", flush=True)

    _NODE_CLASS = RecorderNode
    return RecorderNode


def main(args: list[str] | None = None) -> None:
    """Console entry point: ``python -m bsr_ros.recorder --ros-args -p record.path:=DIR``."""
    from .node_main import run
    from .procs import RT_PRIO_DDS_ENV

    # a recorder must lose nothing, also beside a loop under SCHED_FIFO (the launcher's real
    # time, and lockstep with BSR_LOCKSTEP_FIFO=1), which starved a recorder's DDS threads on
    # the default scheduler (it lost thruster commands): they take each message off the
    # transport as it comes, above the loop; its writing stays on the default scheduler.
    # Where SCHED_FIFO is not permitted the log says so and it runs as before.
    os.environ.setdefault(RT_PRIO_DDS_ENV, str(RECORDER_DDS_PRIO))
    cls = node_class()
    run(cls, args)


if __name__ == "__main__":
    main()
