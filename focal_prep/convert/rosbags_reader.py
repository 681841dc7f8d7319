"""ROS 1 ``.bag`` files and rosbag2 sqlite (``.db3``) folders, read with the rosbags library.

rosbags is a well-kept pure-Python reader of all three bag storages; here it reads only the
two that ``mcap`` cannot (MCAP files, also inside rosbag2 folders, stay on the mcap readers).
Messages are deserialized with the definitions stored in the bag (ROS 1 bags always carry
them; old rosbag2 sqlite bags without them fall back to the ROS 2 Humble type store) and
handed to the alignment as the same ``Streams`` the MCAP reader makes, so the topic mapping
and the alignment are shared.

Failures are named, never tracebacks: an unindexed bag (a recorder stopped before writing
its index), a sqlite file that another process holds locked (a recorder still writing), a
truncated or corrupt sqlite file, a message that cannot be deserialized.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any, Iterator

import yaml

from ..errors import DataError
from .mcap_messages import Sample, Streams, header_stamp


class RecordingBusy(DataError):
    """A recording another process is still writing: flagged now, tried again next time
    (not cached like a broken recording)."""


def rosbag2_storage(folder: Path) -> tuple[str, list[Path]]:
    """Storage plugin name (``sqlite3``, ``mcap``) and data files of a rosbag2 folder, from
    its ``metadata.yaml``."""
    meta_file = folder / "metadata.yaml"
    try:
        info = yaml.safe_load(meta_file.read_text())["rosbag2_bagfile_information"]
        files = [folder / p for p in info.get("relative_file_paths") or []]
        return str(info["storage_identifier"]), files
    except (OSError, yaml.YAMLError, KeyError, TypeError) as e:
        raise DataError(f"unreadable rosbag2 metadata ({type(e).__name__}: {e})", file=str(meta_file)) from None


def iter_bag(path: Path, topics: list[str], schemas: dict[str, str] | None = None) -> Iterator[tuple[str, float, Any]]:
    """(topic, log time s, decoded message) of the wanted topics, in log-time order (rosbags
    reads through the bag's index), one message in memory at a time; ``schemas`` gets each
    topic's message type. Every failure is a DataError naming the file."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    is_ros1 = path.suffix == ".bag"
    if not is_ros1:
        storage, files = rosbag2_storage(path)
        if storage != "sqlite3":
            raise DataError(f"rosbag2 storage {storage!r} is not read through rosbags here", file=str(path))
        for db in files:
            _check_sqlite(db)
    fallback = get_typestore(Stores.ROS1_NOETIC if is_ros1 else Stores.ROS2_HUMBLE)
    try:
        import apsw

        sqlite_errors: tuple[type[BaseException], ...] = (apsw.Error,)
    except ImportError:  # pragma: no cover - rosbags depends on apsw
        sqlite_errors = ()
    msgtype = ""
    wanted = set(topics)
    try:
        with AnyReader([path], default_typestore=fallback) as reader:
            conns = [c for c in reader.connections if c.topic in wanted]
            for c in conns:
                if schemas is not None:
                    schemas[c.topic] = c.msgtype
            if not conns:
                return
            for conn, log_ns, raw in reader.messages(connections=conns):
                msgtype = conn.msgtype
                yield conn.topic, log_ns * 1e-9, reader.deserialize(raw, conn.msgtype)
    except AnyReaderError as e:
        raise DataError(_explain(str(e), is_ros1, msgtype), file=str(path)) from None
    except sqlite_errors as e:
        raise DataError(f"sqlite storage cannot be read ({type(e).__name__}: {e}); the file is truncated or corrupt", file=str(path)) from None
    except (KeyError, ValueError, IndexError, TypeError) as e:  # a definition the type store lacks, a short buffer
        raise DataError(f"message of type {msgtype!r} cannot be deserialized ({type(e).__name__}: {e})", file=str(path)) from None


def read_bag(path: Path, topics: list[str], keep=None) -> Streams:
    """Every message of the wanted topics in log-time order, as ``Streams`` (rosbags reads
    through the bag's index, so storage order is not observable: ``out_of_order`` stays 0).
    ``keep(topic, message, seq)`` is what a sample holds of each message (default: the message)."""
    out = Streams({t: [] for t in topics})
    seq = dict.fromkeys(topics, 0)
    for topic, lt, msg in iter_bag(path, topics, out.schemas):
        out.samples[topic].append(Sample(lt, header_stamp(msg), keep(topic, msg, seq[topic]) if keep else msg, seq[topic]))
        seq[topic] += 1
    for v in out.samples.values():
        v.sort(key=lambda s: s.log_time)
    return out


def _explain(msg: str, is_ros1: bool, msgtype: str) -> str:
    if "not indexed" in msg:
        return "ROS 1 bag is not indexed (the recorder stopped before writing its index); run `rosbag reindex` on it and convert again"
    if "index looks damaged" in msg or "Could not read" in msg:
        return f"ROS 1 bag is damaged ({msg}); `rosbag reindex` may recover it"
    kind = "ROS 1 bag" if is_ros1 else "rosbag2 folder"
    return f"{kind} cannot be read ({msg})" + (f" while decoding {msgtype!r}" if msgtype else "")


def _check_sqlite(db: Path) -> None:
    """Refuse a sqlite file that a writer holds locked or that is truncated, before rosbags
    opens it (rosbags opens sqlite as immutable, which ignores locks: a bag still being
    recorded would be read half-written)."""
    if not db.is_file():
        raise DataError("sqlite file listed in metadata.yaml is missing", file=str(db))
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=0)
        try:
            con.execute("SELECT count(*) FROM messages").fetchone()
            bad = con.execute("PRAGMA quick_check(1)").fetchone()
        finally:
            con.close()
    except sqlite3.OperationalError as e:
        if "locked" in str(e) or "busy" in str(e):
            raise RecordingBusy("sqlite file is locked by another process (a recorder still writing?); convert it once the recording has finished", file=str(db)) from None
        raise DataError(f"sqlite file cannot be read ({e}); truncated or not a rosbag2 database", file=str(db)) from None
    except sqlite3.DatabaseError as e:
        raise DataError(f"sqlite file is truncated or corrupt ({e})", file=str(db)) from None
    if bad and bad[0] != "ok":
        raise DataError(f"sqlite file is truncated or corrupt (integrity check: {bad[0]})", file=str(db))
