"""Bag files: read and write ROS1 ``.bag``, ROS2 sqlite3 and MCAP bags with ``rosbags``.

``BagReader`` yields deserialised messages (``anomalynav.ros.messages`` turns them into
arrays); ``BagWriter`` writes a new bag atomically. ROS2 bags are a folder with
``metadata.yaml`` or a ``.db3`` file; MCAP is a ROS2 folder or a bare ``.mcap`` file. Every
failure of a bag (missing, not a bag, not indexed, truncated, damaged) is one InputError line
naming it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from anomalynav.errors import InputError
from anomalynav.ros.messages import typestore

BagFormat = Literal["ros1", "ros2", "mcap"]
BAG_FORMATS: tuple[str, ...] = ("ros1", "ros2", "mcap")


def _detail(exc: BaseException) -> str:
    """What rosbags, sqlite3 or mcap said, as a short printable phrase (never raw bytes, a
    tuple of arguments or a second line)."""
    if isinstance(exc, UnicodeDecodeError):
        return "a record holds text that is not UTF-8"
    if isinstance(exc, MemoryError | OverflowError):
        return "a record declares an impossible size"
    text = " ".join(str(exc).split())
    if not text or isinstance(exc, AssertionError | KeyError | IndexError | TypeError):
        return f"an inconsistent record ({type(exc).__name__})"
    if " or database missing tables" in text:
        return "no bag tables in the database"
    text = text.split(": ", 1)[1] if text.startswith("Cannot open database ") else text
    return "".join(c if c.isprintable() else "?" for c in text)[:200].rstrip(".")


def _bag_kind(path: Path) -> str:
    """The kind of bag at ``path``, for messages: ROS1, MCAP or ROS2 sqlite3."""
    if path.suffix == ".bag":
        return "ROS1"
    if path.suffix == ".mcap" or (path.is_dir() and any(path.glob("*.mcap"))):
        return "MCAP"
    return "ROS2 sqlite3"


def _open_problem(exc: BaseException, path: Path) -> str:
    """One line saying what is wrong with a bag that rosbags cannot open, and the remedy."""
    if isinstance(exc, OSError):
        return f"cannot read the bag ({exc.strerror or _detail(exc)})"
    kind, text, detail = _bag_kind(path), str(exc), _detail(exc)
    if path.is_dir() and any(w in text for w in ("metadata", "YAML", "Rosbag2 version",
                                                 "files are missing")):
        return f"bad metadata.yaml in the ROS2 bag ({detail})"
    if kind == "MCAP" and "end magic" in text:
        return ("truncated MCAP file (it does not end with the MCAP magic, as when a "
                "recording is cut off): `mcap recover` rebuilds it")
    if "magic is invalid" in text or "seems to be empty" in text:
        return {"ROS1": "not a ROS1 bag (it does not start with #ROSBAG V2.0)",
                "MCAP": "not an MCAP file (it does not start with the MCAP magic)"
                }.get(kind, f"not a {kind} bag ({detail})")
    if "not supported" in text:
        return f"unsupported {kind} bag ({detail})"
    if kind == "ROS1":
        return ("truncated or unindexed ROS1 bag (its index is missing or damaged, as when a "
                "recording is cut off): run `rosbag reindex` on it")
    if kind == "MCAP":
        return f"damaged MCAP file ({detail})"
    if "not a database" in text:
        return "not a ROS2 bag: the .db3 file is not an sqlite3 database"
    return f"truncated or damaged ROS2 sqlite3 bag ({detail})"


class BagReader:
    """Read a ROS1 ``.bag``, a ROS2 sqlite3 bag or an MCAP bag with rosbags' AnyReader.

    Every failure of the bag (missing, not a bag, not indexed, truncated, undecodable
    message) is raised as InputError naming the bag, on one line.

    Example::

        with BagReader(path) as bag:
            for topic, msgtype, log_ns, msg in bag.messages(["/tf"]):
                ...
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._reader: AnyReader | None = None

    def __enter__(self) -> BagReader:
        if not self.path.exists():
            raise InputError("no such bag", self.path)
        if self.path.is_dir() and not (self.path / "metadata.yaml").exists():
            raise InputError("not a ROS2 bag (no metadata.yaml in the folder; a recording "
                             "cut off before it was written? `ros2 bag reindex` writes it)",
                             self.path)
        if self.path.is_file() and self.path.suffix not in (".bag", ".db3", ".mcap"):
            with self.path.open("rb") as f:
                magic = f.read(13)
            if magic.startswith(b"#ROSBAG V"):
                raise InputError("a ROS1 bag must be named *.bag", self.path)
            raise InputError("not a bag (expected a ROS1 .bag, a ROS2 bag folder, a .db3 or "
                             "a .mcap file)", self.path)
        try:
            reader = AnyReader([self.path],
                               default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            reader.open()
        except Exception as exc:  # rosbags raises many kinds for a bad file
            raise InputError(f"not a readable bag: {_open_problem(exc, self.path)}",
                             self.path) from None
        if not all(isinstance(c.topic, str) and isinstance(c.msgtype, str)
                   and isinstance(c.msgcount, int) for c in reader.connections):
            with contextlib.suppress(Exception):
                reader.close()
            raise InputError("damaged bag index: a connection's topic, type or message count "
                             "is not what ROS writes (an edited metadata.yaml?)", self.path)
        self._reader = reader
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._reader is not None:
            with contextlib.suppress(Exception):  # closing a damaged bag may fail too
                self._reader.close()
            self._reader = None

    @property
    def reader(self) -> AnyReader:
        """The open rosbags AnyReader (only inside the ``with`` block)."""
        if self._reader is None:
            raise RuntimeError("BagReader used outside its with block")
        return self._reader

    @property
    def topics(self) -> dict[str, str]:
        """Topic -> message type (``pkg/msg/Name``)."""
        return {c.topic: c.msgtype for c in self.reader.connections}

    def counts(self) -> dict[str, int]:
        """Topic -> number of messages in the bag's index."""
        out: dict[str, int] = {}
        for c in self.reader.connections:
            out[c.topic] = out.get(c.topic, 0) + int(c.msgcount)
        return out

    def require(self, topic: str, types: Iterable[str], what: str) -> str:
        """The message type of ``topic``; InputError naming the bag and topic when the topic is
        missing or of another type."""
        types = tuple(types)
        have = self.topics
        if topic not in have:
            listing = ", ".join(sorted(have)) or "none"
            raise InputError(f"{what} topic {topic} is not in the bag (topics: {listing})",
                             self.path)
        if have[topic] not in types:
            raise InputError(f"{what} topic {topic} has type {have[topic]}, expected "
                             f"{' or '.join(types)}", self.path)
        return have[topic]

    def messages(self, topics: Iterable[str]) -> Iterator[tuple[str, str, int, Any]]:
        """(topic, msgtype, log time ns, message) of ``topics`` in log-time order.

        A bag that ends early, a damaged chunk or a message that does not deserialize raises
        InputError naming the bag (and the topic where known).
        """
        wanted = set(topics)
        conns = [c for c in self.reader.connections if c.topic in wanted]
        if not conns:
            return
        it = self.reader.messages(connections=conns)
        while True:
            try:
                conn, log_ns, raw = next(it)
            except StopIteration:
                return
            except Exception as exc:  # rosbags, sqlite3, mcap, zstd errors
                raise InputError(f"damaged {_bag_kind(self.path)} bag: a chunk or message "
                                 f"record does not read ({_detail(exc)})", self.path) from None
            try:
                msg = self.reader.deserialize(raw, conn.msgtype)
            except Exception as exc:
                raise InputError(f"topic {conn.topic}: message at {log_ns} ns does not "
                                 f"deserialize as {conn.msgtype} ({_detail(exc)})",
                                 self.path) from None
            yield conn.topic, conn.msgtype, int(log_ns), msg


class BagWriter:
    """Write a new bag atomically: ROS1 ``.bag``, ROS2 sqlite3 folder or MCAP.

    The bag is written under a temporary name beside ``out`` and renamed when the ``with``
    block succeeds; an existing ``out`` is refused (InputError): a bag is never replaced.
    For ``mcap``, ``out`` ending in ``.mcap`` gives a bare MCAP file (what Foxglove opens);
    otherwise a ROS2 folder holding one MCAP file. Messages are built with ``self.ts``.

    Example::

        with BagWriter(out, "ros2") as bag:
            bag.write("/mask", stamp, image_msg(bag.ts, stamp, "cam", mask, "32FC1"))
    """

    def __init__(self, out: str | Path, fmt: BagFormat) -> None:
        if fmt not in BAG_FORMATS:
            raise InputError(f"unknown bag format {fmt!r} (use {', '.join(BAG_FORMATS)})")
        self.out = Path(out)
        self.fmt = fmt
        self.ts = typestore("ros1" if fmt == "ros1" else "ros2")
        self._conns: dict[str, Any] = {}
        self._writer: Writer1 | Writer2 | None = None
        self._tmp: Path | None = None
        self._inner = self.out

    def __enter__(self) -> BagWriter:
        if self.out.exists() or self.out.is_symlink():
            raise InputError("exists; refusing to replace it (choose a new name)", self.out)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.", suffix=".tmp",
                                          dir=self.out.parent))
        inner = self._tmp / (self.out.stem if self.out.suffix == ".mcap" else self.out.name)
        if self.fmt == "ros1":
            self._writer = Writer1(inner)
        else:
            plugin = StoragePlugin.MCAP if self.fmt == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer2(inner, version=9, storage_plugin=plugin)
        self._inner = inner
        self._writer.open()
        return self

    def write(self, topic: str, stamp: int, msg: Any) -> None:
        """Serialise ``msg`` (its class names its type) and write it at log time ``stamp`` ns."""
        if self._writer is None:
            raise RuntimeError("BagWriter used outside its with block")
        msgtype = msg.__msgtype__
        key = f"{topic}\0{msgtype}"
        if key not in self._conns:
            self._conns[key] = self._writer.add_connection(topic, msgtype, typestore=self.ts)
        raw = (self.ts.serialize_ros1(msg, msgtype) if self.fmt == "ros1"
               else self.ts.serialize_cdr(msg, msgtype, little_endian=True))
        self._writer.write(self._conns[key], int(stamp), raw)

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        tmp, writer = self._tmp, self._writer
        self._writer = self._tmp = None
        assert tmp is not None and writer is not None
        try:
            writer.close()
            if exc_type is None:
                src = self._inner
                if self.fmt == "mcap" and self.out.suffix == ".mcap":
                    src = self._inner / f"{self._inner.name}.mcap"
                if self.out.exists():
                    raise InputError("appeared while writing; not replaced", self.out)
                os.rename(src, self.out)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
