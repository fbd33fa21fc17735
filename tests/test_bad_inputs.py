"""Generated bad inputs for every command (issue 11): the CLI's error contract, checked.

A small valid world is built once per session (a simulated sortie, its patches, a trained
run, infer and map outputs, ROS bags, a study). Each *case* copies the inputs one command
needs into a fresh folder, damages one of them with a seeded mutation (a file truncated,
bytes flipped, a file or row deleted, a JSON/YAML/CSV value set to NaN, inf, 1e308, -1, a
5000-digit int, a string, null, a list or a 100k-deep nested list, huge floats in a float
patch or an array, a PNG of the wrong size or bit depth, a file of another kind) or passes a
bad option (NaN/inf/negative/zero/huge numbers, an output that is '.', an input folder, or a
folder of someone else's files), and runs ``anomalynav.apps.cli.main(argv)``. The contract:

- exit 0 with a correct result (readable by the project's own reader, finite), or exit 2
  with exactly one stderr line that names a path of the case (option errors may name the
  option or its value instead), no traceback (click's usage error is accepted only where
  the option value is malformed for its type);
- with exit 2 nothing in the case folder changed (no partial output, the previous output
  and the inputs byte-identical); with exit 0 the inputs are unchanged;
- never a temporary (``.*tmp*``, ``.*.old-*``) left in the case folder or in TMPDIR, never
  an uncaught exception, another exit code, a crash or a hang.

Each case runs ``main`` in its own process, forked from a forkserver that has the package
imported (so a case cannot disturb the next one, runs under a memory limit and a timeout,
and its stdout/stderr are captured at the file-descriptor level). All violations of one
command are reported in one assertion message, grouped into distinct failures, each with its
case id, mutation, argv and a rerun line (``--bad-input-only ID``). Options (conftest.py):
``--bad-input-cases N`` (file-mutation cases per command), ``--bad-input-seed S``,
``--bad-input-all-options``, ``--bad-input-jobs J``, ``--bad-input-report FILE`` (JSONL).
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import importlib
import io
import json
import multiprocessing
import os
import random
import re
import resource
import shutil
import signal
import sqlite3
import struct
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml

#: File-mutation cases per command in the default (``make test``) run.
DEFAULT_FILE_CASES = 4
#: Bad-option cases per command in the default run (a seeded sample; all with
#: ``--bad-input-all-options``).
DEFAULT_OPTION_CASES = 5
#: Seconds one case may run before it counts as a hang.
CASE_TIMEOUT_S = 45.0
#: Address space a case may add to its forked process before allocations fail.
CASE_MEMORY_BYTES = 4 << 30
C = "{c}"  # placeholder for the case folder in argv templates
MARKER = "keep.txt"
MARKER_TEXT = "someone else's file: must survive\n"
NO_PROGRESS = "--no-progress"
TEMP_NAME = re.compile(r"^\..*(tmp|\.old-)")
FAMILIES = ("simulate", "show", "extract", "ingest", "train", "evaluate", "infer", "map",
            "plan", "export", "study", "demo", "export-model", "online", "navigate")


# ============================================================================ the world


@dataclass(frozen=True)
class World:
    """The valid inputs every case starts from (one folder, built once per session)."""

    root: Path
    start: str  # plan --start / --goal on the map (metres, "x,y")
    goal: str
    hashes: dict[str, str]


def _cli(*argv: object) -> None:
    """Run the CLI in this process for the world's valid inputs; fail loudly if it fails."""
    from anomalynav.apps.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main([str(a) for a in argv])
    assert rc == 0, f"building the world: {argv}: rc {rc}: {err.getvalue()}"


def _plan_endpoints(map_dir: Path) -> tuple[str, str]:
    """Two traversable cells of the map far apart that ``plan`` connects."""
    from anomalynav.data.artifacts import load_map
    from anomalynav.pipeline.planning import CostModel, plan

    tmap = load_map(map_dir)
    rows, cols = np.nonzero((tmap.count > 0) & (np.nan_to_num(tmap.prob) > 0.6))
    xy = tmap.grid.centre_of(rows, cols)
    order = np.argsort(xy[:, 0])
    for a, b in [(order[0], order[-1]), (order[len(order) // 4], order[-len(order) // 4]),
                 (order[0], order[len(order) // 2])]:
        try:
            plan(tmap, xy[a], xy[b], CostModel(unknown_cost=3.0))
        except Exception:  # try the next pair
            continue
        return f"{xy[a][0]:.3f},{xy[a][1]:.3f}", f"{xy[b][0]:.3f},{xy[b][1]:.3f}"
    raise AssertionError("no plannable pair of cells in the world's map")


def _tree_hashes(root: Path, skip: Path | None = None) -> dict[str, str]:
    """{relative path: sha1 of the bytes, or 'dir'} of everything under ``root``."""
    out: dict[str, str] = {}
    if not root.exists():
        return out
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        if skip is not None and (here == skip or skip in here.parents):
            dirnames[:] = []
            continue
        for d in dirnames:
            out[str((here / d).relative_to(root))] = "dir"
        for f in filenames:
            p = here / f
            try:
                out[str(p.relative_to(root))] = hashlib.sha1(p.read_bytes()).hexdigest()
            except OSError as exc:
                out[str(p.relative_to(root))] = f"unreadable {exc}"
    return out


def build_world(root: Path) -> World:
    """Simulate, extract, train (nvp-fixed and gauss), infer, map, plan, write bags and a
    study (about 20 s)."""
    from bags import Spec, write_bag, write_config

    from anomalynav.data.sortie import read_sortie

    root.mkdir(parents=True, exist_ok=True)
    s, p = root / "sortie", root / "patches"
    _cli("simulate", "--world", "site", "--frames", "4", "--resolution", "128x96",
         "--seed", "0", "--out", s, NO_PROGRESS)
    _cli("extract", s, "--out", p, "--negatives", "gt", "--limit", "24", NO_PROGRESS)
    _cli("train", p, "--train", "pos", "--out", root / "run", "--method", "nvp-fixed",
         "--epochs", "1", "--ae-epochs", "1", "--device", "cpu", NO_PROGRESS)
    _cli("train", p, "--train", "pos", "--out", root / "gauss", "--method", "gauss",
         "--device", "cpu", NO_PROGRESS)  # for navigate --online
    _cli("infer", root / "run", s, "--out", root / "infer", NO_PROGRESS)
    _cli("map", root / "run", s, "--out", root / "map", "--resolution", "0.2", NO_PROGRESS)
    start, goal = _plan_endpoints(root / "map")
    _cli("plan", root / "map", "--start", start, "--goal", goal, "--out", root / "plan",
         "--allow-unknown")
    sortie = read_sortie(s)
    write_bag(root / "log.bag", sortie, Spec(fmt="ros1"))
    write_bag(root / "log2", sortie, Spec(fmt="ros2"))
    write_config(root / "topics.yaml", Spec(fmt="ros1"))
    idx = [int(i) for i in sortie.indices]
    labels = [[idx[0], 80, 60, 2], [idx[1], 40, 40, 1],
              {"frame": idx[2], "u": 90, "v": 50, "label": 2}, [idx[3], 60, 70, 1]]
    (root / "labels.json").write_text(json.dumps(labels, indent=1) + "\n")
    _cli("study", "table", p, "--train", "pos", "--pos", "pos", "--neg", "neg", "--out",
         root / "study", "--methods", "ae", "--modalities", "RGB", "--runs", "1", "--jobs",
         "1", "--epochs", "1", "--ae-epochs", "1", "--train-limit", "12", "--device", "cpu",
         NO_PROGRESS)
    return World(root=root, start=start, goal=goal, hashes=_tree_hashes(root))


# ============================================================================ mutations

#: JSON texts a value is set to; the last is a 100k-deep nested list.
JSON_VALUES = ("NaN", "Infinity", "-Infinity", "1e308", "1e400", "-1", "0",
               "1" + "0" * 4999, '"x"', "null", "[1, 2]", "{}", "true",
               "[" * 100_000 + "]" * 100_000)
YAML_VALUES = (".nan", ".inf", "-.inf", "1.0e+308", "-1", "0", "1" + "0" * 4999, "x",
               "null", "[1, 2]", "{}", "[" * 100_000 + "]" * 100_000)
CSV_VALUES = ("nan", "inf", "-inf", "1e30", "1e400", "-1", "", "text", "0x10", "1" * 400)
FLOAT_VALUES = (1e30, 3e38, -3e38, float("nan"), float("inf"), float("-inf"), -1e30)
NONFINITE_MARKS = ("nan", "inf", "1e3", "1e4", "e+308", "3e+38", "0000000000")


def _truncate(path: Path, rng: random.Random) -> str:
    data = path.read_bytes()
    n = rng.choice([0, 1, rng.randrange(max(1, len(data))), max(0, len(data) - 1)])
    path.write_bytes(data[:n])
    return f"truncated to {n} of {len(data)} bytes"


def _flip(path: Path, rng: random.Random) -> str:
    data = bytearray(path.read_bytes())
    if not data:
        return "flip: empty file left alone"
    k = rng.choice([1, 4, 16])
    spots = sorted(rng.randrange(len(data)) for _ in range(k))
    for i in spots:
        data[i] ^= 1 << rng.randrange(8)
    path.write_bytes(bytes(data))
    return f"flipped one bit in each of {k} bytes at {spots[:4]}{'...' if k > 4 else ''}"


def _delete(path: Path, rng: random.Random) -> str:
    if path.is_dir():
        shutil.rmtree(path)
        return "folder deleted"
    path.unlink()
    return "file deleted"


def _tiny_png() -> bytes:
    ok, buf = cv2.imencode(".png", np.full((4, 4, 3), 7, np.uint8))
    assert ok
    return buf.tobytes()


def _npy_bytes() -> bytes:
    f = io.BytesIO()
    np.save(f, np.arange(6, dtype=np.float32).reshape(2, 3))
    return f.getvalue()


SWAPS: dict[str, Callable[[], bytes]] = {
    "png": _tiny_png, "json": lambda: b'{"format": "something else"}\n',
    "npy": _npy_bytes, "text": lambda: b"hello\n", "empty": lambda: b"",
    "csv": lambda: b"a,b\n1,2\n", "binary": lambda: bytes(range(256)) * 4,
}


def _swap(path: Path, rng: random.Random) -> str:
    kinds = [k for k in SWAPS if k != path.suffix.lstrip(".")]
    kind = rng.choice(kinds)
    if path.is_dir():
        shutil.rmtree(path)
        path.write_bytes(SWAPS[kind]())
        return f"folder replaced by a {kind} file"
    path.write_bytes(SWAPS[kind]())
    return f"replaced by a {kind} file"


def _empty_dir(path: Path, rng: random.Random) -> str:
    for child in path.iterdir():
        shutil.rmtree(child) if child.is_dir() else child.unlink()
    return "folder emptied"


def _tree_paths(node: Any, here: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    yield here
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _tree_paths(v, (*here, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _tree_paths(v, (*here, i))


def _set_at(tree: Any, where: tuple[Any, ...], value: Any) -> Any:
    if not where:
        return value
    node = tree
    for k in where[:-1]:
        node = node[k]
    node[where[-1]] = value
    return tree


def _pick_path(tree: Any, rng: random.Random) -> tuple[Any, ...]:
    paths = list(_tree_paths(tree))
    leaves = [p for p in paths if p]
    return rng.choice(leaves or paths)


SENTINEL = "BADINPUTSENTINEL"


def _set_json(path: Path, rng: random.Random) -> str:
    tree = json.loads(path.read_text(encoding="utf-8"))
    where = _pick_path(tree, rng)
    value = rng.choice(JSON_VALUES)
    text = json.dumps(_set_at(tree, where, SENTINEL), indent=1)
    path.write_text(text.replace(json.dumps(SENTINEL), value), encoding="utf-8")
    return f"set {_where(where)} = {_short(value)}"


def _del_json(path: Path, rng: random.Random) -> str:
    tree = json.loads(path.read_text(encoding="utf-8"))
    keys = [p for p in _tree_paths(tree) if p]
    if not keys:
        return _set_json(path, rng)
    where = rng.choice(keys)
    node = tree
    for k in where[:-1]:
        node = node[k]
    del node[where[-1]]
    path.write_text(json.dumps(tree, indent=1), encoding="utf-8")
    return f"deleted {_where(where)}"


def _set_yaml(path: Path, rng: random.Random) -> str:
    tree = yaml.safe_load(path.read_text(encoding="utf-8"))
    where = _pick_path(tree, rng)
    value = rng.choice(YAML_VALUES)
    text = yaml.safe_dump(_set_at(tree, where, SENTINEL), default_flow_style=False)
    path.write_text(text.replace(SENTINEL, value), encoding="utf-8")
    return f"set {_where(where)} = {_short(value)}"


def _del_yaml(path: Path, rng: random.Random) -> str:
    tree = yaml.safe_load(path.read_text(encoding="utf-8"))
    keys = [p for p in _tree_paths(tree) if p]
    where = rng.choice(keys)
    node = tree
    for k in where[:-1]:
        node = node[k]
    del node[where[-1]]
    path.write_text(yaml.safe_dump(tree), encoding="utf-8")
    return f"deleted {_where(where)}"


def _where(where: tuple[Any, ...]) -> str:
    return "".join(f"[{k!r}]" for k in where) or "the root"


def _short(value: object) -> str:
    text = str(value)
    return text if len(text) <= 24 else f"{text[:10]}...({len(text)} chars)"


def _rows(path: Path) -> list[list[str]]:
    return list(csv.reader(path.read_text(encoding="utf-8").splitlines()))


def _write_rows(path: Path, rows: list[list[str]]) -> None:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    path.write_text(buf.getvalue(), encoding="utf-8")


def _csv_drop_row(path: Path, rng: random.Random) -> str:
    rows = _rows(path)
    if len(rows) < 2:
        return _truncate(path, rng)
    i = rng.randrange(1, len(rows))
    del rows[i]
    _write_rows(path, rows)
    return f"deleted row {i}"


def _csv_header_only(path: Path, rng: random.Random) -> str:
    _write_rows(path, _rows(path)[:1])
    return "kept only the header"


def _csv_drop_header(path: Path, rng: random.Random) -> str:
    _write_rows(path, _rows(path)[1:])
    return "deleted the header"


def _csv_set_cell(path: Path, rng: random.Random) -> str:
    rows = _rows(path)
    if len(rows) < 2:
        return _truncate(path, rng)
    i = rng.randrange(1, len(rows))
    j = rng.randrange(len(rows[i]))
    value = rng.choice(CSV_VALUES)
    rows[i][j] = value
    _write_rows(path, rows)
    return f"set row {i} column {rows[0][j] if j < len(rows[0]) else j} = {_short(value)!r}"


def _csv_extra_cell(path: Path, rng: random.Random) -> str:
    rows = _rows(path)
    i = rng.randrange(len(rows))
    rows[i].append("7")
    _write_rows(path, rows)
    return f"row {i} has an extra cell"


def _csv_dup_row(path: Path, rng: random.Random) -> str:
    rows = _rows(path)
    if len(rows) < 2:
        return _truncate(path, rng)
    i = rng.randrange(1, len(rows))
    rows.insert(i, list(rows[i]))
    _write_rows(path, rows)
    return f"row {i} duplicated"


def _read_png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img


def _write_png(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    path.write_bytes(buf.tobytes())


def _png_size(path: Path, rng: random.Random) -> str:
    img = _read_png(path)
    h, w = img.shape[:2]
    nw, nh = rng.choice([(1, 1), (16, 16), (w + 1, h), (w * 2, h * 2), (w, max(1, h // 2))])
    _write_png(path, cv2.resize(img, (nw, nh), interpolation=cv2.INTER_NEAREST))
    return f"resized {w}x{h} -> {nw}x{nh}"


def _png_depth(path: Path, rng: random.Random) -> str:
    img = _read_png(path)
    chans = 1 if img.ndim == 2 else img.shape[2]
    first = img if img.ndim == 2 else img[..., 0]
    choices: dict[str, Callable[[], np.ndarray]] = {
        "16-bit": lambda: img.astype(np.uint16) * 257,
        "8-bit": lambda: (img >> 8).astype(np.uint8),
        "1-channel": lambda: first, "3-channel": lambda: np.dstack([first] * 3),
        "4-channel": lambda: np.dstack([first] * 4)}
    del choices["16-bit" if img.dtype == np.uint16 else "8-bit"]
    del choices[f"{chans}-channel"]
    name = rng.choice(sorted(choices))
    out = np.ascontiguousarray(choices[name]())
    _write_png(path, out)
    return f"rewritten as {name} ({out.dtype} {out.shape}; was {img.dtype} {img.shape})"


def _png_values(path: Path, rng: random.Random) -> str:
    img = _read_png(path)
    flat_n = img.shape[0] * img.shape[1]
    k = rng.choice([1, 10, flat_n])
    idx = np.array(rng.sample(range(flat_n), k))
    rows, cols = np.unravel_index(idx, img.shape[:2])
    if img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 4:  # float32 in 4 x 8 bit
        f = np.ascontiguousarray(img).view("<f4")[..., 0].copy()
        value = rng.choice(FLOAT_VALUES)
        f[rows, cols] = value
        _write_png(path, np.ascontiguousarray(f).view(np.uint8).reshape(*f.shape, 4))
        return f"float patch: {k} pixels = {value}"
    value = rng.choice([65535, 60000] if img.dtype == np.uint16 else [3, 7, 200, 255])
    img = img.copy()
    img[rows, cols] = value
    _write_png(path, img)
    return f"{k} pixels = {value} ({img.dtype})"


def _npy_values(path: Path, rng: random.Random) -> str:
    arr = np.load(path, allow_pickle=False)
    value = rng.choice(FLOAT_VALUES) if arr.dtype.kind == "f" else rng.choice(
        [-1, np.iinfo(arr.dtype).max if arr.dtype.kind in "iu" else 1])
    flat = arr.reshape(-1).copy()
    k = rng.choice([1, 10, flat.size]) if flat.size else 0
    flat[rng.sample(range(flat.size), min(k, flat.size))] = value
    np.save(path, flat.reshape(arr.shape))
    return f"{k} of {arr.size} values = {value}"


def _npy_kind(path: Path, rng: random.Random) -> str:
    arr = np.load(path, allow_pickle=False)
    choices: list[tuple[str, Callable[[], np.ndarray]]] = [
        ("float64", lambda: arr.astype(np.float64)), ("int64", lambda: np.nan_to_num(
            arr).astype(np.int64)), ("float16", lambda: arr.astype(np.float16)),
        ("bool", lambda: arr.astype(bool)), ("transposed", lambda: arr.T.copy()),
        ("flattened", lambda: arr.reshape(-1)), ("empty (0, 0)", lambda: np.zeros(
            (0, 0), arr.dtype)), ("0-d", lambda: np.array(arr.reshape(-1)[0])),
        ("extra axis", lambda: arr[None]),
    ]
    name, make = rng.choice(choices)
    np.save(path, make())
    return f"array rewritten as {name} (was {arr.dtype} {arr.shape})"


def _npy_pickle(path: Path, rng: random.Random) -> str:
    np.save(path, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    return "array rewritten as a pickled object array"


def _st_parts(path: Path) -> tuple[dict[str, Any], bytes, int]:
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    return json.loads(data[8:8 + n]), data, 8 + n


def _st_write(path: Path, header: dict[str, Any], body: bytes) -> None:
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    path.write_bytes(struct.pack("<Q", len(raw)) + raw + body)


def _st_values(path: Path, rng: random.Random) -> str:
    header, data, start = _st_parts(path)
    names = sorted(k for k, v in header.items() if k != "__metadata__" and v["dtype"] == "F32")
    name = rng.choice(names)
    lo, hi = header[name]["data_offsets"]
    arr = np.frombuffer(data[start + lo:start + hi], "<f4").copy()
    value = rng.choice(FLOAT_VALUES)
    k = rng.choice([1, arr.size])
    arr[rng.sample(range(arr.size), k)] = value
    path.write_bytes(data[:start + lo] + arr.tobytes() + data[start + hi:])
    return f"tensor {name}: {k} of {arr.size} values = {value}"


def _st_header(path: Path, rng: random.Random) -> str:
    header, data, start = _st_parts(path)
    names = sorted(k for k in header if k != "__metadata__")
    name = rng.choice(names)
    op = rng.choice(["shape", "dtype", "drop", "offsets", "length"])
    if op == "shape":
        header[name]["shape"] = [*header[name]["shape"], 2]
    elif op == "dtype":
        header[name]["dtype"] = rng.choice(["F16", "I64", "BOOL", "XYZ"])
    elif op == "drop":
        del header[name]
    elif op == "offsets":
        header[name]["data_offsets"] = [0, 10**12]
    else:
        path.write_bytes(struct.pack("<Q", 2**62) + data[8:])
        return "header length field = 2**62"
    _st_write(path, header, data[start:])
    return f"header of tensor {name}: {op} changed"


def _sqlite_update(path: Path, rng: random.Random) -> str:
    con = sqlite3.connect(path)
    try:
        tables = sorted(r[0] for r in con.execute(
            "SELECT name FROM sqlite_master WHERE type='table' AND name NOT LIKE 'sqlite_%'"))
        if not tables:
            return "no tables"
        table = rng.choice(tables)
        cols = [r[1] for r in con.execute(f"PRAGMA table_info({table})")]
        col = rng.choice(cols)
        value = rng.choice([None, "x", 1e308, -1, b"\x00\x01", "[" * 1000])
        con.execute(f"UPDATE {table} SET {col} = ?", (value,))
        con.commit()
    except sqlite3.Error as exc:  # a constraint: fall back to deleting the rows
        con.execute(f"DELETE FROM {table}")
        con.commit()
        return f"{table}: rows deleted ({exc})"
    finally:
        con.close()
    return f"{table}.{col} = {_short(value)} in every row"


Op = Callable[[Path, random.Random], str]
COMMON: dict[str, Op] = {"truncate": _truncate, "flip": _flip, "delete": _delete,
                         "swap": _swap}
OPS: dict[str, dict[str, Op]] = {
    "json": {**COMMON, "set": _set_json, "set2": _set_json, "set3": _set_json,
             "del": _del_json},
    "yaml": {**COMMON, "set": _set_yaml, "set2": _set_yaml, "del": _del_yaml},
    "csv": {**COMMON, "drop_row": _csv_drop_row, "header_only": _csv_header_only,
            "drop_header": _csv_drop_header, "set_cell": _csv_set_cell,
            "set_cell2": _csv_set_cell, "extra_cell": _csv_extra_cell,
            "dup_row": _csv_dup_row},
    "png": {**COMMON, "size": _png_size, "depth": _png_depth, "values": _png_values,
            "values2": _png_values},
    "npy": {**COMMON, "values": _npy_values, "values2": _npy_values, "kind": _npy_kind,
            "pickle": _npy_pickle},
    "safetensors": {**COMMON, "values": _st_values, "values2": _st_values,
                    "header": _st_header},
    "sqlite": {**COMMON, "update": _sqlite_update, "update2": _sqlite_update},
    "bin": dict(COMMON),
    "dir": {"delete": _delete, "empty": _empty_dir, "swap": _swap},
}


def _kind(path: Path) -> str:
    if path.is_dir():
        return "dir"
    suffix = path.suffix.lstrip(".")
    return {"json": "json", "yaml": "yaml", "csv": "csv", "png": "png", "npy": "npy",
            "safetensors": "safetensors", "sqlite": "sqlite", "db3": "sqlite"}.get(suffix,
                                                                                "bin")


# ============================================================================ cases


@dataclass
class Case:
    """One command run on damaged inputs (argv templates use ``{c}`` for the case folder)."""

    id: str
    family: str
    argv: list[str]
    inputs: tuple[str, ...]
    owned: tuple[str, ...]  # what the command may write (relative to the case folder)
    check: str  # name of the output check for exit 0
    target: str | None = None  # mutated file/folder (relative)
    op: str | None = None
    option: str | None = None  # the bad option (option cases)
    value: str | None = None
    usage_ok: bool = False  # click's usage error is an acceptable answer
    marker_dir: str | None = None  # a folder of someone else's files (must survive)
    timeout: float = CASE_TIMEOUT_S
    entry: str = "anomalynav.apps.cli:main"
    description: str = ""

    def resolved(self, root: Path) -> list[str]:
        """argv with the case folder filled in."""
        return [a.replace(C, str(root)) for a in self.argv]


def _p(*parts: str) -> str:
    return "/".join((C, *parts))


def _base(family: str, rng: random.Random, world: World, target: str | None = None
          ) -> tuple[list[str], tuple[str, ...], tuple[str, ...], str]:
    """(argv, inputs, owned outputs, check) of a valid run of one command."""
    if family == "simulate":
        return (["simulate", "--world", "site", "--frames", "1", "--resolution", "48x32",
                 "--out", _p("out"), NO_PROGRESS], (), ("out",), "sortie")
    if family == "show":
        return (["show", _p("sortie"), "--out", _p("out.png"), "--frames", "2"], ("sortie",),
                ("out.png",), "png")
    if family == "extract":
        if target is not None and target.startswith("labels"):
            negatives = _p("labels.json")
        else:
            negatives = rng.choice(["gt", _p("labels.json"), None])
        neg = ["--negatives", negatives] if negatives else []
        return (["extract", _p("sortie"), "--out", _p("out"), *neg, "--limit", "10",
                 NO_PROGRESS], ("sortie", "labels.json"), ("out",), "extract")
    if family == "ingest":
        bag = "log2" if target is not None and target.startswith("log2") else (
            "log.bag" if target is not None and target.startswith("log.bag")
            else rng.choice(["log.bag", "log2"]))
        return (["ingest", _p(bag), "--config", _p("topics.yaml"), "--out", _p("out"),
                 NO_PROGRESS], (bag, "topics.yaml"), ("out",), "sortie")
    if family == "train":
        method = rng.choice(["ae", "nvp-fixed", "svdd-hard"])
        modalities = rng.choice(["RGB+G+N", "RGB+D+A", "D"])
        return (["train", _p("patches"), "--train", "pos", "--out", _p("out"), "--method",
                 method, "--modalities", modalities, "--epochs", "1", "--ae-epochs", "1",
                 "--device", "cpu", NO_PROGRESS], ("patches",), ("out",), "run")
    if family == "evaluate":
        return (["evaluate", _p("run"), _p("patches"), "--pos", "pos", "--neg", "neg",
                 "--json", _p("out.json"), NO_PROGRESS], ("run", "patches"),
                ("out.json", "out_roc.png"), "metrics")
    if family == "infer":
        extra = ["--evaluate"] if rng.random() < 0.3 else []
        return (["infer", _p("run"), _p("sortie"), "--out", _p("out"), *extra, NO_PROGRESS],
                ("run", "sortie"), ("out",), "infer")
    if family == "map":
        return (["map", _p("run"), _p("sortie"), "--out", _p("out"), "--resolution", "0.25",
                 NO_PROGRESS], ("run", "sortie"), ("out",), "map")
    if family == "plan":
        return (["plan", _p("map"), "--start", world.start, "--goal", world.goal, "--out",
                 _p("out"), "--allow-unknown"], ("map",), ("out",), "plan")
    if family == "export":
        to = rng.choice(["out.bag", "out.mcap", "out"])
        return (["export", _p("infer"), _p("map"), "--to", _p(to), NO_PROGRESS],
                ("infer", "map", "sortie"), (to,), "bag")
    if family == "study":
        sub = rng.choice(["report", "report", "table"])
        if sub == "report":
            fmt = rng.choice(["md", "latex", "html"])
            return (["study", "report", _p("study"), "--format", fmt, "--out", _p("out.txt")],
                    ("study",), ("out.txt",), "text")
        return (["study", "table", _p("patches"), "--train", "pos", "--pos", "pos", "--neg",
                 "neg", "--out", _p("study"), "--methods", "ae", "--modalities", "RGB",
                 "--runs", "1", "--jobs", "1", "--epochs", "1", "--ae-epochs", "1",
                 "--train-limit", "12", "--device", "cpu", NO_PROGRESS],
                ("study", "patches"), ("study",), "study")
    if family == "demo":
        return ["demo", "--out", _p("out"), NO_PROGRESS], (), ("out",), "demo"
    if family == "export-model":
        step = rng.choice(["1", "2"])
        return (["export-model", _p("run"), "--to", _p("out.onnx"), "--cell-step", step],
                ("run",), ("out.onnx",), "onnx")
    if family == "online":
        return (["online", _p("sortie"), "--from-scratch", "--min-rows", "10", "--out",
                 _p("out"), NO_PROGRESS], ("sortie",), ("out",), "infer")
    if family == "navigate":  # two simulated seconds: three frames, scored, fused, walked
        online = target is None and rng.random() < 0.3  # learning while it walks (gauss)
        run = "gauss" if online else "run"
        return (["navigate", _p(run), *(["--online"] if online else []), "--out", _p("out"),
                 "--time-limit", "2", NO_PROGRESS], (run,), ("out",), "navigate")
    raise ValueError(family)


#: What each command reads, as (group, glob relative to the world); a group is picked first,
#: so the 24 frame PNGs do not crowd out the single CSV files.
SORTIE_TARGETS = (("sortie", "sortie/sortie.json"), ("sortie", "sortie/poses.csv"),
                  ("sortie", "sortie/footholds.csv"), ("frames", "sortie/frames/*_rgb.png"),
                  ("frames", "sortie/frames/*_depth.png"),
                  ("frames", "sortie/frames/*_label.png"),
                  ("frames", "sortie/frames/*_hazard.png"), ("folders", "sortie/frames"),
                  ("world", "sortie/world/world.json"), ("world", "sortie/world/height.npy"),
                  ("world", "sortie/world/hazard.png"), ("folders", "sortie/world"))
RUN_TARGETS = (("run", "run/model.json"), ("run", "run/model.json"),
               ("run", "run/model.safetensors"), ("run", "run/model.safetensors"),
               ("run", "run"))
PATCH_TARGETS = (("patches", "patches/pos/*_rgb.png"), ("patches", "patches/pos/*_depth.png"),
                 ("patches", "patches/pos/*_depth_3d_?.png"),
                 ("patches", "patches/pos/*_normals_?.png"),
                 ("patches", "patches/neg/*.png"), ("folders", "patches/pos"),
                 ("folders", "patches/neg"))
INFER_TARGETS = (("infer", "infer/infer.json"), ("infer", "infer/infer.json"),
                 ("infer", "infer/scores/*.npy"), ("infer", "infer/scores/*.npy"),
                 ("infer", "infer/overlays/*.png"), ("folders", "infer/scores"))
MAP_TARGETS = (("map", "map/map.json"), ("map", "map/map.json"), ("map", "map/prob.npy"),
               ("map", "map/count.npy"), ("map", "map/nav2.yaml"),
               ("map", "map/nav2_cost.yaml"), ("map", "map/nav2.pgm"))
TARGETS: dict[str, tuple[tuple[str, str], ...]] = {
    "show": SORTIE_TARGETS,
    "extract": (*SORTIE_TARGETS, ("labels", "labels.json"), ("labels", "labels.json")),
    "ingest": (("bag", "log.bag"), ("bag", "log2/metadata.yaml"), ("bag", "log2/*.db3"),
               ("config", "topics.yaml"), ("config", "topics.yaml")),
    "train": PATCH_TARGETS,
    "evaluate": (*RUN_TARGETS, *PATCH_TARGETS),
    "infer": (*RUN_TARGETS, *SORTIE_TARGETS),
    "export-model": RUN_TARGETS,
    "online": SORTIE_TARGETS,
    "navigate": RUN_TARGETS,
    "map": (*RUN_TARGETS, *SORTIE_TARGETS),
    "plan": MAP_TARGETS,
    "export": (*INFER_TARGETS, *MAP_TARGETS, ("sortie", "sortie/sortie.json"),
               ("sortie", "sortie/poses.csv")),
    "study": (("study", "study/results.sqlite"),),
}


def file_case(family: str, seed: int, world: World) -> Case:
    """The seeded file-mutation case ``family:file:seed``."""
    case_id = f"{family}:file:{seed}"
    rng = random.Random(case_id)
    groups = sorted({g for g, pattern in TARGETS[family] if any(world.root.glob(pattern))})
    group = rng.choice(groups)
    candidates = sorted({p for g, pattern in TARGETS[family] if g == group
                         for p in world.root.glob(pattern)})
    path = rng.choice(candidates)
    target = str(path.relative_to(world.root))
    op = rng.choice(sorted(OPS[_kind(path)]))
    argv, inputs, owned, check = _base(family, rng, world, target)
    return Case(id=case_id, family=family, argv=argv, inputs=inputs, owned=owned,
                check=check, target=target, op=op)


def _numbers(kind: str) -> list[tuple[str, bool]]:
    """Bad values of an int or float option: (text, click may reject it as malformed)."""
    if kind == "int":
        return [("0", False), ("-1", False), (str(10**30), False), ("1.5", True),
                ("x", True)]
    return [("nan", False), ("inf", False), ("-inf", False), ("-1", False), ("0", False),
            ("1e308", False), ("1e-320", False), ("x", True)]


#: Bad options per command: (option, values); "int"/"float" expand to ``_numbers``.
OPTIONS: dict[str, list[tuple[str, Any]]] = {
    "simulate": [("--frames", "int"), ("--pitch", "float"), ("--seed", ["-1", "-5"]),
                 ("--resolution", ["0x0", "-48x32", "nanxnan", "48x", "1e9x1e9",
                                   "100000x100000", "48.5x32", "4x4"]),
                 ("--world", ["moon"]), ("--condition", ["snow"])],
    "show": [("--frames", "int")],
    "extract": [("--limit", "int"), ("--horizon", "float"), ("--max-views", "int"),
                ("--window", ["0", "-1", "2", "1000001", str(10**30)]),
                ("--seed", ["-1"]), ("--negatives", ["nope.json", _p("sortie"), "GT"])],
    "ingest": [("--every", "int"), ("--max-frames", "int"),
               ("--config", [_p("nope.yaml"), _p("log2")])],
    "train": [("--epochs", ["0", "-1", ("x", True)]), ("--ae-epochs", ["0", "-1"]),
              ("--batch-size", ["0", "-1", str(10**30)]), ("--lr", "float"),
              ("--seed", ["-1", str(10**30)]), ("--modalities", ["", "RGB+RGB", "rgb"]),
              ("--train", ["nope", ".."]), ("--monitor-pos", ["pos"])],
    "evaluate": [("--pos", ["nope", "", ".."]), ("--neg", ["pos"]),
                 ("--roc", [_p("patches"), "."])],
    "infer": [("--threshold", "float"), ("--every", "int")],
    "map": [("--resolution", "float"), ("--every", "int"), ("--frame-id", [""]),
            ("--target-rate", ["nan", "-1", "0.5"]),
            ("--traversable-logit", ["nan", "inf", "-1", "0", "3"]),
            ("--border-px", ["-1", str(10**30), ("1.5", True)]),
            ("--full-confidence-m", ["0", "-1", "nan"]),
            ("--full-confidence-cos", ["-1", "nan", "2"])],
    "plan": [("--start", ["nan,nan", "inf,0", "1e308,1e308", "1,2,3", "x,y", "-1e308,0"]),
             ("--goal", ["nan,0", "1e308,-1e308"]), ("--lethal-p", "float"),
             ("--free-p", "float"), ("--k", "float"), ("--inflate", "float")],
    "export": [("--format", ["ros3", "ros1"]), ("--sortie", [_p("nope"), _p("map")]),
               ("--camera-frame", [""])],
    "study": [("--runs", ["0", "-1"]), ("--jobs", ["0", "-1"]), ("--epochs", ["0", "-1"]),
              ("--train-limit", ["0", "-1"]), ("--threads", ["0", "-1"]),
              ("--methods", ["bogus", ""]), ("--modalities", ["XYZ", ""]),
              ("--backend", ["ray2"]), ("--format", ["pdf"]), ("--repeats", ["0", "-1"]),
              ("--test", ["bad", "sun=", "sun=a,b,c"])],
    "demo": [("--seed", [])],
    "export-model": [("--cell-step", ["0", "-1", str(10**30)])],
    "online": [("--min-rows", "int"), ("--buffer-frames", "int"), ("--recent-rows", "int"),
               ("--replay-rows", ["-1", str(10**30)]),
               ("--prior-weight", "float"), ("--seed", ["-1"]),
               ("--modalities", ["", "XYZ", "RGB+RGB"]), ("--model", [_p("nope"), _p("sortie")])],
    "navigate": [("--time-limit", "float"), ("--frame-interval", "float"),
                 ("--footprint", "float"), ("--unknown-cost", "float"),
                 ("--decisive-range", ["nan", "inf", "-1", "1e308"]),
                 ("--world-seed", ["-1", str(10**30)]), ("--seed", ["-1", str(10**30)]),
                 ("--condition", ["snow", ""]),
                 ("--start", ["nan,nan", "1e308,0", "1,2,3", "x,y", "-5,-5"]),
                 ("--goal", ["inf,0", "1e30,1e30", "0.5,0.5"]), ("--device", ["tpu"])],
}
#: Output-location cases: (name, how the output path is replaced).
OUT_CASES = ("marker", "dot", "input", "inside_input", "file")
FOLDER_OUT = {"simulate", "extract", "ingest", "train", "infer", "map", "demo", "plan",
              "study", "online", "navigate"}


def _study_argv(option: str, world: World) -> tuple[list[str], tuple[str, ...],
                                                    tuple[str, ...], str]:
    if option == "--format":
        return (["study", "report", _p("study"), "--out", _p("out.txt")], ("study",),
                ("out.txt",), "text")
    if option == "--repeats":
        return (["study", "timing", "--methods", "ae", "--repeats", "1"], (), (), "none")
    if option == "--test":
        return (["study", "incremental", _p("patches"), "--base", "pos", "--add", "neg",
                 "--out", _p("inc"), "--method", "ae", "--modalities", "RGB", "--epochs",
                 "1", "--ae-epochs", "1", "--train-limit", "8", NO_PROGRESS],
                ("patches",), ("inc",), "study")
    return (["study", "table", _p("patches"), "--train", "pos", "--pos", "pos", "--neg",
             "neg", "--out", _p("new"), "--methods", "ae", "--modalities", "RGB", "--runs",
             "1", "--jobs", "1", "--epochs", "1", "--ae-epochs", "1", "--train-limit", "8",
             "--device", "cpu", NO_PROGRESS], ("patches",), ("new",), "study")


def _set_option(argv: list[str], option: str, value: str) -> list[str]:
    argv = list(argv)
    if option in argv:
        argv[argv.index(option) + 1] = value
        return argv
    flag = NO_PROGRESS in argv
    if flag:
        argv.remove(NO_PROGRESS)
    return [*argv, option, value, *([NO_PROGRESS] if flag else [])]


def option_cases(family: str, world: World) -> list[Case]:
    """Every bad-option and output-location case of one command, in a fixed order."""
    cases: list[Case] = []
    rng = random.Random(f"{family}:options")
    for option, values in OPTIONS[family]:
        expanded = _numbers(values) if isinstance(values, str) else [
            v if isinstance(v, tuple) else (v, False) for v in values]
        for value, usage_ok in expanded:
            if family == "study":
                argv, inputs, owned, check = _study_argv(option, world)
            else:
                argv, inputs, owned, check = _base(family, random.Random(rng.random()), world)
            if family == "train" and option == "--monitor-pos":
                argv = [*argv, "--monitor-pos", value]
            elif family == "study" and option == "--test":
                argv = _set_option(argv, option, value)
            else:
                argv = _set_option(argv, option, value)
            cases.append(Case(id=f"{family}:opt:{len(cases)}", family=family, argv=argv,
                              inputs=inputs, owned=owned, check=check, option=option,
                              value=value, usage_ok=usage_ok))
    out_option = {"evaluate": "--json", "export": "--to", "study": "--out",
                  "export-model": "--to"}.get(family,
                                                                               "--out")
    for how in OUT_CASES:
        argv, inputs, owned, check = _base(family, random.Random(rng.random()), world)
        if family == "study":
            argv, inputs, owned, check = _study_argv("--runs", world)
        first_input = next((a for a in argv[1:] if a.startswith(C) and a != argv[
            argv.index(out_option) + 1]), None)
        marker_dir = None
        if how == "marker":
            value, marker_dir = _p("precious"), "precious"
        elif how == "dot":
            value = "."
        elif how == "input":
            if first_input is None:
                continue
            value = first_input
        elif how == "inside_input":
            if first_input is None:
                continue
            value = first_input + "/sub"
        else:  # an existing file where a folder goes (a file output may overwrite one)
            if family not in FOLDER_OUT:
                continue
            value = _p("precious.txt")
        owned_here: tuple[str, ...] = () if how in ("marker", "dot", "input", "file") \
            else owned
        beside = {"plan": ("path.csv", "plan.json", "plan.png"),
                  "study": ("results.sqlite", "results.sqlite-journal")}.get(family)
        if beside and how in ("marker", "dot", "input"):  # these write beside other files
            base = {"marker": "precious/", "dot": "", "input": value.replace(C + "/", "")
                    + "/"}[how]
            owned_here = tuple(f"{base}{n}" for n in beside)
        if how == "inside_input":
            owned_here = (value.replace(C + "/", ""),)
            if family == "evaluate":
                owned_here += (owned_here[0] + "_roc.png",)
        timeout = 5.0 if family == "demo" else CASE_TIMEOUT_S
        cases.append(Case(id=f"{family}:opt:{len(cases)}", family=family,
                          argv=_set_option(argv, out_option, value), inputs=inputs,
                          owned=owned_here, check=check, option=out_option, value=value,
                          marker_dir=marker_dir, timeout=timeout,
                          description=f"output = {how}"))
    return cases


# ============================================================================ running


@dataclass
class Outcome:
    """What happened when a case ran."""

    rc: int | None = None
    exc: str | None = None
    exc_message: str = ""
    where: str = ""
    traceback: str = ""
    stdout: str = ""
    stderr: str = ""
    module: str = ""
    exitcode: int | None = None  # of the forked process
    timed_out: bool = False
    elapsed: float = 0.0
    cpu: float = 0.0


@dataclass
class Violation:
    """One broken promise of the contract."""

    kind: str
    detail: str
    signature: str = ""


@dataclass
class Result:
    """A case, its outcome and what is wrong with it."""

    case: Case
    root: Path
    outcome: Outcome
    violations: list[Violation] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _innermost(tb: traceback.StackSummary) -> str:
    frames = [f for f in tb if "anomalynav" in f.filename] or list(tb)
    if not frames:
        return "?"
    f = frames[-1]
    name = f.filename
    if "anomalynav/" in name:
        name = "anomalynav/" + name.rsplit("anomalynav/", 1)[1]
    return f"{name}:{f.lineno} in {f.name}"


def _vm_size() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    return 0


def _child(entry: str, argv: list[str], cwd: str, hdir: str, mem_bytes: int) -> None:
    """Run one case in this (forked) process; write result.json into ``hdir``."""
    t_entry = time.time()
    os.setsid()
    with contextlib.suppress(Exception):  # die with the forkserver (pytest killed)
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    h = Path(hdir)
    tmp = h / "tmp"
    tmp.mkdir(exist_ok=True)
    os.environ["TMPDIR"] = str(tmp)
    os.environ["MPLBACKEND"] = "Agg"
    tempfile.tempdir = None
    os.chdir(cwd)
    with contextlib.suppress(Exception):
        import torch

        torch.set_num_threads(1)
    if mem_bytes:
        with contextlib.suppress(ValueError, OSError):
            limit = _vm_size() + mem_bytes
            resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    sys.stdout.flush()
    sys.stderr.flush()
    for fd, name in ((1, "stdout"), (2, "stderr")):
        f = os.open(h / name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(f, fd)
        os.close(f)
    result: dict[str, Any] = {"t_entry": t_entry}
    t0 = time.perf_counter()
    try:
        module, name = entry.split(":")
        fn = getattr(importlib.import_module(module), name)
        with contextlib.suppress(Exception):
            result["module"] = importlib.import_module("anomalynav").__file__
        result["rc"] = fn(argv)
    except SystemExit as exc:
        result["rc"] = exc.code if isinstance(exc.code, int) else 1
        result["exc"] = "SystemExit"
        result["where"] = _innermost(traceback.extract_tb(exc.__traceback__))
    except BaseException as exc:
        try:
            result["exc"] = type(exc).__name__
            result["exc_message"] = str(exc).splitlines()[0][:300] if str(exc) else ""
            result["where"] = _innermost(traceback.extract_tb(exc.__traceback__))
            result["traceback"] = "".join(traceback.format_exception(exc))[-4000:]
        except BaseException:
            result.setdefault("exc", "MemoryError")
    finally:
        result["elapsed"] = time.perf_counter() - t0
        result["t_end"] = time.time()
        ru = resource.getrusage(resource.RUSAGE_SELF)
        kids = resource.getrusage(resource.RUSAGE_CHILDREN)
        result["cpu"] = ru.ru_utime + ru.ru_stime + kids.ru_utime + kids.ru_stime
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        part = h / "result.json.part"
        part.write_text(json.dumps(result, default=str))
        part.rename(h / "result.json")


_PRELOAD = ["numpy", "cv2", "torch", "matplotlib.pyplot", "torch.utils.tensorboard",
            "scipy.ndimage", "skimage", "anomalynav.apps.cli", "anomalynav.models.detector",
            "anomalynav.data.anna", "anomalynav.data.sortie", "anomalynav.ros.bag",
            "anomalynav.pipeline.infer", "anomalynav.pipeline.mapping",
            "anomalynav.pipeline.planning", "anomalynav.pipeline.extract",
            "anomalynav.ros.ingest", "anomalynav.ros.export", "anomalynav.sim",
            "anomalynav.metrics", "anomalynav.experiments", "anomalynav.models.train", __name__]
#: Set while the forkserver starts: importing this module there warms it up (_warm_up).
WARM_ENV = "_ANOMALYNAV_BAD_INPUT_FORKSERVER"


def _warm_up() -> None:
    """In the forkserver, before any fork: pay the first-call costs once, start no thread.

    torch's first ops and matplotlib's font cache otherwise cost each forked case about a
    second. One intra-op thread, no OpenCV pool: nothing that does not survive a fork.
    """
    import io as _io

    import matplotlib.pyplot as plt
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.LeakyReLU(),
                              torch.nn.Flatten(), torch.nn.Linear(4 * 30 * 30, 2))
    opt = torch.optim.Adam(net.parameters())
    loss = net(torch.rand(2, 3, 32, 32)).pow(2).sum()
    loss.backward()
    opt.step()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1], label="x")
    ax.imshow(np.zeros((4, 4)))
    ax.legend()
    fig.savefig(_io.BytesIO(), format="png")
    plt.close(fig)


if os.environ.get(WARM_ENV) == "1" and multiprocessing.parent_process() is None:
    _warm_up()


def _context() -> multiprocessing.context.BaseContext:
    """The forkserver context; the server is started warm (see _warm_up)."""
    from multiprocessing import forkserver

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(_PRELOAD)  # type: ignore[attr-defined]
    # Python 3.11's forkserver ignores the parent's sys.path: give it this folder so that
    # it can preload (and warm up) this module instead of every case importing it again.
    saved = os.environ.get("PYTHONPATH")
    here = str(Path(__file__).resolve().parent)
    os.environ["PYTHONPATH"] = os.pathsep.join([here, *([saved] if saved else [])])
    os.environ[WARM_ENV] = "1"
    try:
        forkserver.ensure_running()
    finally:
        del os.environ[WARM_ENV]
        if saved is None:
            del os.environ["PYTHONPATH"]
        else:
            os.environ["PYTHONPATH"] = saved
    return ctx


def _copy_inputs(world: World, case: Case, root: Path) -> None:
    """Copy the case's inputs from the world, pointing recorded paths at the copies."""
    root.mkdir(parents=True)
    for name in case.inputs:
        src, dst = world.root / name, root / name
        if src.is_dir():
            shutil.copytree(src, dst)
        else:
            shutil.copy2(src, dst)
    old, new = str(world.root), str(root)
    for p in root.rglob("*"):
        if p.suffix in (".json", ".yaml") and p.is_file():
            text = p.read_text(encoding="utf-8")
            if old in text:
                p.write_text(text.replace(old, new), encoding="utf-8")
    if case.marker_dir is not None:
        (root / case.marker_dir).mkdir()
        (root / case.marker_dir / MARKER).write_text(MARKER_TEXT)
    (root / MARKER).write_text(MARKER_TEXT)
    (root / "precious.txt").write_text(MARKER_TEXT)


def prepare(world: World, case: Case, root: Path) -> None:
    """The case folder: inputs copied, the mutation applied (its description recorded)."""
    _copy_inputs(world, case, root)
    if case.target is not None and case.op is not None:
        path = root / case.target
        op = OPS[_kind(path)][case.op]
        what = op(path, random.Random(f"{case.id}/mutation"))
        case.description = f"{case.target}: {what}"
    elif case.option is not None and not case.description:
        case.description = f"{case.option} {_short(case.value)!r}"


def run_cases(cases: list[Case], world: World, base: Path, jobs: int,
              mem_bytes: int = CASE_MEMORY_BYTES) -> list[Result]:
    """Prepare and run every case (``jobs`` at once); check each against the contract."""
    ctx = _context()
    results: list[Result] = []
    pending: list[tuple[Case, Path, Path, dict[str, str]]] = []
    for case in cases:
        folder = base / case.id.replace(":", "_")
        if folder.exists():
            shutil.rmtree(folder)
        root, hdir = folder / "c", folder / "h"
        prepare(world, case, root)
        hdir.mkdir()
        pending.append((case, root, hdir, _tree_hashes(root)))
    running: dict[Any, tuple[Case, Path, Path, dict[str, str], float]] = {}
    done: list[tuple[Case, Path, Path, dict[str, str], Outcome]] = []
    try:
        while pending or running:
            while pending and len(running) < jobs:
                case, root, hdir, before = pending.pop(0)
                proc = ctx.Process(target=_child, args=(case.entry, case.resolved(root),
                                                        str(root), str(hdir), mem_bytes))
                proc.start()
                running[proc] = (case, root, hdir, before, time.monotonic())
            for proc, (case, root, hdir, before, t0) in list(running.items()):
                killed = proc.is_alive() and time.monotonic() - t0 > case.timeout
                if proc.is_alive() and not killed:
                    continue
                if killed:
                    _kill(proc.pid)
                proc.join()
                _kill(proc.pid, only_group=True)  # workers it may have left behind
                outcome = _read_outcome(hdir, proc.exitcode, killed, time.monotonic() - t0)
                done.append((case, root, hdir, before, outcome))
                del running[proc]
            time.sleep(0.01)
    finally:  # interrupted: leave no case running
        for proc in running:
            _kill(proc.pid)
    for case, root, hdir, before, outcome in done:
        result = Result(case=case, root=root, outcome=outcome)
        check_contract(result, before, hdir / "tmp", world.root)
        results.append(result)
    results.sort(key=lambda r: cases.index(r.case))
    return results


def _kill(pid: int, only_group: bool = False) -> None:
    """SIGKILL a case process (unless ``only_group``) and its process group."""
    if not only_group:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, signal.SIGKILL)


def _read_outcome(hdir: Path, exitcode: int | None, timed_out: bool, elapsed: float
                  ) -> Outcome:
    out = Outcome(exitcode=exitcode, timed_out=timed_out, elapsed=elapsed)
    for name in ("stdout", "stderr"):
        with contextlib.suppress(OSError):
            setattr(out, name, (hdir / name).read_text(errors="replace"))
    with contextlib.suppress(OSError, ValueError):
        data = json.loads((hdir / "result.json").read_text())
        out.rc = data.get("rc")
        out.exc = data.get("exc")
        out.exc_message = data.get("exc_message", "")
        out.where = data.get("where", "")
        out.traceback = data.get("traceback", "")
        out.module = data.get("module", "")
        out.elapsed = data.get("elapsed", elapsed)
        out.cpu = data.get("cpu", 0.0)
    return out


# ============================================================================ the contract


def _strict_json(path: Path) -> Any:
    """JSON as the standard has it: NaN and Infinity are errors."""
    def reject(name: str) -> None:
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(path.read_text(encoding="utf-8"), parse_constant=reject)


def _check_jsons(out: Path) -> list[str]:
    problems = []
    files = [out] if out.is_file() else sorted(out.rglob("*.json")) if out.is_dir() else []
    for f in files:
        if f.suffix == ".json":
            try:
                _strict_json(f)
            except (OSError, ValueError) as exc:
                problems.append(f"{f.name}: {exc}")
    return problems


def _finite(name: str, arr: np.ndarray, allow_nan: bool = False) -> list[str]:
    a = np.asarray(arr, dtype=np.float64)
    bad = np.isinf(a) if allow_nan else ~np.isfinite(a)
    return [f"{name}: {int(bad.sum())} non-finite values"] if bad.any() else []


def _check_output(check: str, out: Path, outcome: Outcome, world_root: Path) -> list[str]:
    """Problems with the output of a run that exited 0 (empty list: looks correct)."""
    from anomalynav.data.anna import load_anna
    from anomalynav.data.sortie import read_sortie

    if check == "none":
        return []
    if check == "text":
        text = out.read_text(encoding="utf-8") if out.is_file() else outcome.stdout
        return [] if text.strip() else ["empty report"]
    if not out.exists():
        return [f"{out.name} was not written"]
    problems = _check_jsons(out)
    if check == "sortie":
        s = read_sortie(out)
        if len(s) == 0:
            problems.append("a sortie without frames")
        problems += _finite("poses", s.poses) + _finite("stamps", s.stamps)
        if len(s):
            f = s.frame(0)
            problems += _finite("frame 0 depth", f.depth)
    elif check == "png":
        if cv2.imread(str(out), cv2.IMREAD_UNCHANGED) is None:
            problems.append("not a readable PNG")
    elif check == "extract":
        for sub in ("pos", "neg"):
            if (out / sub).is_dir() and any((out / sub).iterdir()):
                ps = load_anna(out, [sub], modalities="RGB+D+G+N", progress=False)
                problems += _finite(f"{sub} patches", ps.x)
    elif check == "run":
        from anomalynav.models.detector import Detector

        det = Detector.load(out)
        if not np.isfinite(det.threshold_):
            problems.append(f"threshold {det.threshold_}")
        probe = load_anna(world_root / "patches", ["pos"],
                          modalities=det.modalities, progress=False)
        problems += _finite("scores of valid patches", det.score(probe))
    elif check == "metrics":
        res = _strict_json(out)
        for key in ("auroc", "tpr_at_5fpr"):
            v = res.get(key)
            if not (isinstance(v, float | int) and 0 <= v <= 1):
                problems.append(f"{key} = {v}")
    elif check == "infer":
        files = sorted((out / "scores").glob("*.npy"))
        if not files:
            problems.append("no score maps")
        for f in files[:3]:
            problems += _finite(f"scores/{f.name}", np.load(f, allow_pickle=False), True)
    elif check == "map":
        from anomalynav.data.artifacts import load_map

        tmap = load_map(out)
        known = tmap.count > 0
        p = tmap.prob[known]
        if not (np.isfinite(p).all() and ((p >= 0) & (p <= 1)).all()):
            problems.append("known cells with a probability outside [0, 1]")
        if not (np.isfinite(tmap.resolution) and tmap.resolution > 0):
            problems.append(f"resolution {tmap.resolution}")
        problems += _finite("origin", tmap.origin)
    elif check == "plan":
        from anomalynav.data.artifacts import read_path_csv

        base = out if out.is_dir() else out.parent
        xy = read_path_csv(base / "path.csv")
        if len(xy) == 0:
            problems.append("an empty path")
        problems += _finite("path", xy)
    elif check == "bag":
        from anomalynav.ros.bag import BagReader

        with BagReader(out) as bag:
            n = sum(1 for _ in bag.messages(bag.topics))
        if n == 0:
            problems.append("a bag without messages")
    elif check == "study":
        db = out if out.name == "results.sqlite" else out / "results.sqlite"
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            ok = con.execute("PRAGMA integrity_check").fetchone()[0]
        finally:
            con.close()
        if ok != "ok":
            problems.append(f"results.sqlite: {ok}")
    elif check == "onnx":
        from anomalynav.deploy.runtime import OnnxDetector

        det = OnnxDetector.load(out)
        probe = load_anna(world_root / "patches", ["pos"], modalities=det.modalities,
                          progress=False)
        problems += _finite("scores of valid patches", det.score(probe))
    elif check == "navigate":
        from anomalynav.data.artifacts import read_path_csv

        record = _strict_json(out / "navigate.json")
        if record.get("outcome") not in ("reached", "stuck", "time limit"):
            problems.append(f"navigate.json outcome {record.get('outcome')!r}")
        problems += _finite("walked path", read_path_csv(out / "path.csv"))
        problems += _check_output("map", out / "map", outcome, world_root)
        if len(read_sortie(out / "sortie")) == 0:
            problems.append("a walked sortie without frames")
    elif check == "demo" and not (out / "report.html").is_file():
        problems.append("no report.html")
    return problems


def _names_a_path(line: str, case: Case, root: Path) -> bool:
    if str(root) in line:
        return True
    tokens = [a for a in case.resolved(root) if a and not a.startswith("-")]
    if case.option is not None:
        tokens += [case.option]
        if case.value and len(case.value) > 1:
            tokens.append(case.value.replace(C, str(root)))
        elif case.value:
            tokens.append(case.value)
    for t in tokens:
        if (t.startswith((".", "/")) or t == case.value or t == case.option) and re.search(
                r"(?<![\w/.])" + re.escape(t) + r"(?![\w/])", line):
            return True
    if case.option is not None and not case.option.startswith("--out"):
        stem = case.option.lstrip("-").lower()
        stems = {stem, stem.replace("-", "_"), stem.replace("-", " "), stem.rstrip("s"),
                 re.sub("ies$", "y", stem)}
        return any(x and x in line.lower() for x in stems)
    return False


def _under(rel: str, owned: tuple[str, ...]) -> bool:
    for o in owned:
        o = o.strip("/")
        if o in (".", "") or rel == o or rel.startswith(o + "/"):
            return True
    return False


def _signature(family: str, kind: str, case: Case, detail: str) -> str:
    if kind == "traceback":
        what = detail
    elif case.target:
        what = f"{re.sub(r'[0-9]{5,6}', '*', case.target)} {case.op.rstrip('0123456789')}"
    else:
        out = case.description if case.description.startswith("output") else ""
        what = f"{case.option} {out}".strip()
    return f"{family} | {kind} | {what}"


def check_contract(result: Result, before: dict[str, str], tmpdir: Path, world_root: Path
                   ) -> None:
    """Fill ``result.violations`` (and notes) from the outcome and the case folder."""
    case, root, o = result.case, result.root, result.outcome
    v = result.violations

    def add(kind: str, detail: str, sig: str | None = None) -> None:
        v.append(Violation(kind, detail, sig or _signature(case.family, kind, case, detail)))

    after = _tree_hashes(root)
    err_lines = [line for line in o.stderr.splitlines() if line.strip()]
    if o.timed_out:
        add("timeout", f"still running after {case.timeout:.0f} s")
    elif o.rc is None and o.exc is None:
        add("crash", f"process died (exit code {o.exitcode}) without a result")
    if o.exc is not None and o.exc != "SystemExit":
        add("traceback", f"{o.exc} at {o.where}", None)
        v[-1].detail = f"{o.exc} at {o.where}: {o.exc_message}"
    if o.rc is not None and o.rc not in (0, 2):
        add("exit code", f"exit code {o.rc}")
    if "Traceback" in o.stderr:
        add("traceback in stderr", err_lines[-1][:200] if err_lines else "")
    if o.rc == 2 and o.exc is None:
        usage = any(line.startswith("Usage:") for line in err_lines) and "Error" in o.stderr
        if usage:
            if not case.usage_ok:
                add("usage error", err_lines[-1][:200])
        elif len(err_lines) != 1:
            kind = ("message lines (warnings)" if any("Warning" in x for x in err_lines)
                    else "message lines (C library)" if any(x.startswith("lib") for x in
                                                              err_lines)
                    else "message lines")
            add(kind, f"{len(err_lines)} stderr lines: "
                + " | ".join(line[:120] for line in err_lines[:4]))
        elif not _names_a_path(err_lines[0], case, root):
            add("message names no path", err_lines[0][:200])
        changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
        new = [k for k in changed if k not in before]
        gone = [k for k in changed if k in before]
        if new:
            add("partial output", f"new after exit 2: {new[:5]}")
        if gone:
            add("changed on exit 2", f"changed or deleted: {gone[:5]}")
    if o.rc == 0 and o.exc is None:
        changed = sorted(k for k in set(before) | set(after)
                         if before.get(k) != after.get(k) and not _under(k, case.owned)
                         and not TEMP_NAME.match(Path(k).name))
        if changed:
            add("input changed", f"changed or deleted on exit 0: {changed[:5]}")
        if not case.owned:
            if case.check != "none":
                add("wrong result", "exit 0 where the output location must be refused")
        else:
            out = root / case.owned[0]
            try:
                problems = _check_output(case.check, out, o, world_root)
            except Exception as exc:
                problems = [f"unreadable output: {type(exc).__name__}: {exc}"[:300]]
            for p in problems:
                add("wrong result", p)
        if case.target or case.value:
            text = f"{case.description} {case.value}".lower()
            if any(m in text for m in NONFINITE_MARKS):
                result.notes.append(f"accepted: {case.description}")
        if err_lines and not any("Traceback" in line for line in err_lines):
            result.notes.append("stderr on exit 0: " + " | ".join(err_lines[:2])[:200])
    if case.marker_dir is not None:
        m = root / case.marker_dir / MARKER
        if not (m.is_file() and m.read_text() == MARKER_TEXT):
            add("marker lost", f"{case.marker_dir}/{MARKER} of someone else was removed")
    temps = [k for k in after if TEMP_NAME.match(Path(k).name)]
    if temps and not o.timed_out:  # a killed process cannot clean up
        add("temporary left", str(temps[:3]))
    if tmpdir.is_dir() and not o.timed_out:
        left = sorted(p.name for p in tmpdir.iterdir())
        if left:
            add("temporary left", f"in TMPDIR: {left[:3]}")


# ============================================================================ reporting


def _shown_argv(case: Case) -> str:
    return "anomalynav " + " ".join(
        (a.replace(C, "C") if len(a) < 80 else _short(a)) if " " not in a else repr(a)
        for a in case.argv)


def report(results: list[Result], family: str) -> str:
    """One readable block per distinct failure of a command (empty: no violation)."""
    by_sig: dict[str, list[tuple[Result, Violation]]] = {}
    for r in results:
        for viol in r.violations:
            by_sig.setdefault(viol.signature, []).append((r, viol))
    if not by_sig:
        return ""
    bad = sum(1 for r in results if r.violations)
    lines = [f"{family}: {bad} of {len(results)} cases break the bad-input contract "
             f"({len(by_sig)} distinct failures); C = the case folder"]
    for sig, hits in sorted(by_sig.items()):
        r, viol = min(hits, key=lambda h: len(" ".join(h[0].case.argv)))
        ids = sorted({h[0].case.id for h in hits})
        lines += [f"- [{viol.kind}] {sig.split(' | ', 2)[2]}  ({len(ids)} case"
                  f"{'s' if len(ids) > 1 else ''}: {', '.join(ids[:6])}"
                  f"{' ...' if len(ids) > 6 else ''})",
                  f"    e.g. {r.case.id}: {r.case.description}",
                  f"    argv: {_shown_argv(r.case)}", f"    got: {viol.detail[:300]}",
                  f"    rerun: pytest tests/test_bad_inputs.py --bad-input-only {r.case.id}"
                  f"  (case folder {r.root})"]
    return "\n".join(lines)


def _jsonl(results: list[Result], path: str | None) -> None:
    if not path:
        return
    with open(path, "a", encoding="utf-8") as f:
        for r in results:
            f.write(json.dumps({
                "id": r.case.id, "family": r.case.family, "description": r.case.description,
                "argv": _shown_argv(r.case), "rc": r.outcome.rc, "exc": r.outcome.exc,
                "where": r.outcome.where, "elapsed": round(r.outcome.elapsed, 3),
                "cpu": round(r.outcome.cpu, 3),
                "stderr": r.outcome.stderr[-500:],
                "violations": [{"kind": x.kind, "detail": x.detail[:300],
                                "signature": x.signature} for x in r.violations],
                "notes": r.notes}) + "\n")


# ============================================================================ the tests


@dataclass(frozen=True)
class Settings:
    """The suite's budget and selection (pytest options, see conftest.py)."""

    file_cases: int
    option_cases: int | None  # None: all
    seed: int
    only: frozenset[str]
    jobs: int
    report: str | None


@pytest.fixture(scope="session")
def settings(request: pytest.FixtureRequest) -> Settings:
    """The options of this run."""
    cfg = request.config
    n = cfg.getoption("--bad-input-cases", default=0) or DEFAULT_FILE_CASES
    only = cfg.getoption("--bad-input-only", default=None) or ""
    jobs = cfg.getoption("--bad-input-jobs", default=0) or min(2, os.cpu_count() or 1)
    all_opts = cfg.getoption("--bad-input-all-options", default=False)
    soak = bool(cfg.getoption("--bad-input-cases", default=0))
    return Settings(file_cases=n, option_cases=None if all_opts or soak else
                    DEFAULT_OPTION_CASES, seed=cfg.getoption("--bad-input-seed", default=0),
                    only=frozenset(s.strip() for s in only.split(",") if s.strip()),
                    jobs=jobs, report=cfg.getoption("--bad-input-report", default=None))


@pytest.fixture(scope="session")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    """The valid inputs, built once per session (the case forkserver starts meanwhile)."""
    _context()
    return build_world(tmp_path_factory.mktemp("bad-inputs") / "world")


def cases_for(family: str, world: World, s: Settings) -> list[Case]:
    """The cases of one command under the settings (seeded, reproducible)."""
    cases = option_cases(family, world)
    if s.option_cases is not None and len(cases) > s.option_cases:
        rng = random.Random(f"{family}:option-sample:{s.seed}")
        outs = [c for c in cases if c.description.startswith("output")]
        rest = [c for c in cases if c not in outs]
        k = max(0, s.option_cases - 2)
        cases = sorted(rng.sample(rest, min(k, len(rest))) + rng.sample(outs, min(2, len(
            outs))), key=lambda c: int(c.id.rsplit(":", 1)[1]))
    if family in TARGETS:
        cases += [file_case(family, s.seed + i, world) for i in range(s.file_cases)]
    if s.only:
        every = option_cases(family, world)
        cases = [c for c in every if c.id in s.only]
        cases += [file_case(family, int(i.rsplit(":", 1)[1]), world) for i in s.only
                  if i.startswith(f"{family}:file:")]
    return cases


@pytest.mark.parametrize("family", FAMILIES)
def test_bad_inputs_follow_the_contract(family: str, world: World, settings: Settings,
                                        tmp_path_factory: pytest.TempPathFactory) -> None:
    """Every generated bad input of one command: exit 0 and correct, or one line and exit 2."""
    cases = cases_for(family, world, settings)
    if not cases:
        return
    base = tmp_path_factory.mktemp(f"cases-{family}")
    results = run_cases(cases, world, base, settings.jobs)
    _jsonl(results, settings.report)
    modules = {r.outcome.module for r in results if r.outcome.module}
    import anomalynav

    assert modules <= {anomalynav.__file__}, f"cases ran another anomalynav: {modules}"
    assert _tree_hashes(world.root) == world.hashes, "a case changed the shared world"
    for r in results:
        if not r.violations:
            shutil.rmtree(r.root.parent, ignore_errors=True)
    text = report(results, family)
    assert not text, "\n" + text


# ---------------------------------------------------------------- the harness checks itself


def _planted(argv: list[str]) -> int:
    """A fake command whose first argument says how it misbehaves (harness self-check)."""
    how, out = argv[0], Path(argv[1])
    if how == "traceback":
        raise KeyError("planted")
    if how == "temp":
        (out.parent / f".{out.name}.abc.tmp").write_text("x")
    elif how == "lines":
        print("anomalynav: error: first line", file=sys.stderr)
    elif how == "exit1":
        return 1
    elif how == "changed":
        (out / MARKER).write_text("overwritten")
    elif how == "wrong":
        out.mkdir(exist_ok=True)
        (out / "summary.json").write_text('{"format": "anomalynav.extract", "x": NaN}')
        return 0
    elif how == "hang":
        time.sleep(60)
    elif how == "tmpdir":
        tempfile.mkstemp()
    elif how == "c_stderr":
        os.write(2, b"libfoo: warning\n")
    elif how == "nopath":
        print("anomalynav: error: something is wrong", file=sys.stderr)
        return 2
    elif how == "ok":
        out.mkdir()
        (out / "summary.json").write_text('{"format": "anomalynav.extract"}')
        return 0
    print(f"anomalynav: error: {out}: refused", file=sys.stderr)
    return 2


PLANTED = {"traceback": "traceback", "temp": "temporary left", "lines": "message lines",
           "exit1": "exit code", "changed": "changed on exit 2", "wrong": "wrong result",
           "hang": "timeout", "tmpdir": "temporary left", "c_stderr": "message lines (C library)",
           "nopath": "message names no path", "refuse": None, "ok": None}


def test_harness_catches_planted_violations(world: World, tmp_path: Path) -> None:
    """The checks are not vacuous: each planted misbehaviour is found, good ones pass."""
    cases = [Case(id=f"planted:{how}", family="planted", argv=[how, _p("precious")],
                  inputs=(), owned=("precious",) if how in ("ok", "wrong") else (),
                  check="extract", marker_dir=None if how in ("ok", "wrong") else "precious",
                  timeout=3.0, entry=f"{__name__}:_planted", option="--out")
             for how in PLANTED]
    results = run_cases(cases, world, tmp_path, jobs=2)
    for r in results:
        want = PLANTED[r.case.id.split(":")[1]]
        kinds = [x.kind for x in r.violations]
        if want is None:
            assert kinds == [], (r.case.id, r.violations, r.outcome)
        else:
            assert want in kinds, (r.case.id, kinds, r.outcome)
    assert report([r for r in results if r.violations], "planted").count("rerun:") >= 5
