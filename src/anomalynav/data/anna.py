"""The ANNA dataset's on-disk patch layout: read and write folders of 32x32 samples.

A sample is a set of PNG files sharing a prefix (``00042`` or a time stamp)::

    <p>_rgb.png                       8-bit, 3 channels; cv2.imread returns R,G,B
    <p>_depth.png                     float32 z-depth (metres)
    <p>_depth_3d_x/_y/_z.png          float32 gravity-aligned point (metres)
    <p>_normals_x/_y/_z.png           float32 gravity-aligned unit normal
    <p>_ir.png                        optional, ignored (the paper does not use IR)

A float file holds the raw little-endian bytes of an HxW float32 array as an HxWx4 8-bit
PNG, which is how the authors' labeller wrote them (``patch.dtype = np.uint8`` before
``cv2.imwrite``). The colour file holds R,G,B arrays handed to ``cv2.imwrite`` unchanged, so
the file itself stores them swapped and ``cv2.imread`` gives R,G,B back.

Differences from the authors' loader, on purpose: every file list is matched by prefix (their
depth_3d and normals lists are unsorted, so channels of different samples could be paired),
and an unreadable, missing or odd-sized file is an error instead of being skipped.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from anomalynav.atomic import atomic_dir
from anomalynav.cores import usable_cores
from anomalynav.data.modalities import DEFAULT_WINDOW, MAX_RANGE_M, ModalitySet, invalid_raw
from anomalynav.data.patchset import PATCH_SIZE, PatchSet
from anomalynav.errors import InputError
from anomalynav.jsonfile import read_json
from anomalynav.pngfile import read_png

__all__ = ["FLOAT_SUFFIXES", "REQUIRED_SUFFIXES", "RGB_SUFFIX", "load_anna", "write_anna"]

log = logging.getLogger(__name__)

RGB_SUFFIX = "_rgb.png"
DEPTH_SUFFIX = "_depth.png"
POINTS_SUFFIXES = ("_depth_3d_x.png", "_depth_3d_y.png", "_depth_3d_z.png")
NORMALS_SUFFIXES = ("_normals_x.png", "_normals_y.png", "_normals_z.png")
IR_SUFFIX = "_ir.png"
#: ``format`` of the summary.json an extract output holds (``anomalynav.pipeline.extract``).
EXTRACT_FORMAT = "anomalynav.extract"
#: Float32-in-RGBA files, in the order they are read.
FLOAT_SUFFIXES = (DEPTH_SUFFIX, *POINTS_SUFFIXES, *NORMALS_SUFFIXES)
#: Every file a sample must have.
REQUIRED_SUFFIXES = (RGB_SUFFIX, *FLOAT_SUFFIXES)
#: Every suffix that marks a file as part of a sample (none is a suffix of another).
_ALL_SUFFIXES = (*REQUIRED_SUFFIXES, IR_SUFFIX)
#: Samples per thread-pool task: big enough that the pool's overhead does not matter.
_CHUNK = 128
#: write_anna names samples with a 5-digit counter; past it string order != number order.
_MAX_COUNTER = 100_000


def _describe(img: np.ndarray) -> str:
    chans = 1 if img.ndim == 2 else img.shape[2]
    return f"{img.shape[1]}x{img.shape[0]} {chans}-channel {img.dtype}"


def _read_png(path: str, channels: int) -> np.ndarray:
    """Read an 8-bit ``channels``-channel 32x32 PNG exactly as stored; InputError otherwise."""
    img = read_png(path)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != channels:
        what = "an 8-bit 3-channel colour PNG" if channels == 3 else (
            "a float32 patch stored as an 8-bit 4-channel PNG")
        raise InputError(f"expected {what}, got a {_describe(img)} image", path)
    if img.shape[:2] != (PATCH_SIZE, PATCH_SIZE):
        raise InputError(f"patch is {img.shape[1]}x{img.shape[0]} pixels, expected "
                         f"{PATCH_SIZE}x{PATCH_SIZE}", path)
    return img


def _scan(folder: Path, visited: dict[tuple[int, int], Path]) -> dict[str, set[str]]:
    """Walk ``folder`` once (recursively, following links); map each prefix path to its suffixes.

    Hidden files and folders (leading ``.``) are skipped: they are temporary folders of an
    interrupted ``write_anna`` or macOS ``._`` resource files, never samples. ``visited``
    (folder identity -> the walk's start) is shared by the walks of one load: a folder
    reached twice within one walk (a symlink loop) is skipped; one already reached by an
    earlier walk means two folder arguments overlap (samples would load twice): an error.
    """
    samples: dict[str, set[str]] = {}
    stack = [str(folder)]
    while stack:
        current = stack.pop()
        try:
            st = os.stat(current)
            key = (st.st_dev, st.st_ino)
            if key in visited:
                if visited[key] is not folder:
                    raise InputError(f"reached from both {str(visited[key])!r} and "
                                     f"{str(folder)!r}: the folders overlap", current)
                continue
            visited[key] = folder
            entries = list(os.scandir(current))
        except OSError as exc:
            raise InputError(f"cannot list folder: {exc.strerror}", current) from exc
        for entry in entries:
            if entry.name.startswith("."):
                continue
            try:
                is_dir = entry.is_dir()  # follows symlinks, like the authors' os.walk
            except OSError:
                is_dir = False
            if is_dir:
                stack.append(entry.path)
                continue
            for suffix in _ALL_SUFFIXES:
                if entry.name.endswith(suffix) and len(entry.name) > len(suffix):
                    prefix = os.path.join(current, entry.name[: -len(suffix)])
                    samples.setdefault(prefix, set()).add(suffix)
                    break
    return samples


def _find_samples(root: Path, folders: Sequence[str | os.PathLike[str]]) -> list[str]:
    """Absolute prefix paths of every complete sample: folders in the given order, each sorted."""
    if not root.is_dir():
        raise InputError("data root not found" if not root.exists() else "not a folder", root)
    if not folders:
        raise InputError("no folders given to load", root)
    result: list[str] = []
    visited: dict[tuple[int, int], Path] = {}
    for folder in folders:
        path = root / folder
        if not path.exists():
            raise InputError("folder not found", path)
        if not path.is_dir():
            raise InputError("not a folder", path)
        found = _scan(path, visited)
        if not any(s - {IR_SUFFIX} for s in found.values()):
            raise InputError("no ANNA samples (<prefix>_rgb.png, _depth.png, ...) in this folder "
                             "or below it", path)
        # Sort by the rgb file's path: the order the authors' loader gives its rows.
        for prefix in sorted(found, key=lambda p: p + RGB_SUFFIX):
            for suffix in REQUIRED_SUFFIXES:
                if suffix not in found[prefix]:
                    have = len(found[prefix] & set(REQUIRED_SUFFIXES))
                    raise InputError(f"missing file: sample {os.path.basename(prefix)} has only "
                                     f"{have} of its {len(REQUIRED_SUFFIXES)} files",
                                     prefix + suffix)
            result.append(prefix)
    return result


def recorded_extraction(root: Path, folders: Sequence[str | os.PathLike[str]]
                        ) -> tuple[int, bool]:
    """How the patches of ``folders`` were extracted: the FALS window (px) and whether the
    frames' depth speckles were filled first (``data.depthclean.speckles_filled``).

    Read from the nearest extract summary.json (``options.window``,
    ``options.fill_speckles``) at or above each folder, up to ``root``; ``DEFAULT_WINDOW``
    and no filling where none is found or it predates the key. InputError if they differ.
    """
    top = root.resolve()
    found: dict[tuple[int, bool], Path] = {}
    for folder in folders:
        path = (root / folder).resolve()
        for parent in (path, *path.parents):
            summary = parent / "summary.json"
            if summary.is_file():
                desc = read_json(summary, what="extract summary")
                if isinstance(desc, dict) and desc.get("format") == EXTRACT_FORMAT:
                    options = desc.get("options")
                    options = options if isinstance(options, dict) else {}
                    window = options.get("window", DEFAULT_WINDOW)
                    if isinstance(window, bool) or not isinstance(window, int):
                        raise InputError(f"options.window must be an integer, got "
                                         f"{str(window)[:40]!r}", summary)
                    filled = options.get("fill_speckles", False)
                    if not isinstance(filled, bool):
                        raise InputError(f"options.fill_speckles must be true or false, got "
                                         f"{str(filled)[:40]!r}", summary)
                    found.setdefault((window, filled), summary)
                    break
            if parent == top or top not in parent.parents:
                break
    if len({w for w, _ in found}) > 1:
        raise InputError(f"the folders were extracted with different normals windows "
                         f"({', '.join(map(str, sorted({w for w, _ in found})))} px); a model "
                         f"trains on one", root)
    if len(found) > 1:
        raise InputError("the folders were extracted with and without filled depth "
                         "speckles; a model trains on one kind (extract them again)", root)
    return next(iter(found), (DEFAULT_WINDOW, False))


def _run_chunks(n: int, work: Callable[[int, int], int], progress: bool, desc: str,
                workers: int | None) -> int:
    """Run ``work(lo, hi)`` over [0, n) in chunks on threads; sum the results.

    On failure the error of the first failing chunk (in order) is raised, so the reported
    file does not depend on thread timing: chunks start in order, so every chunk before a
    failing one has started and is waited for, and only later ones are cancelled.
    """
    total = 0
    errors: list[tuple[int, BaseException]] = []
    # One thread per core: a 32x32 PNG decodes in ~0.1 ms and the Python around it holds
    # the GIL, so the pool's default (cores + 4) was 1.6x slower on 2 cores.
    if workers is None:
        workers = usable_cores()
    with tqdm(total=n, unit="patch", desc=desc, disable=None if progress else True) as bar, \
            ThreadPoolExecutor(max_workers=workers) as pool:
        futures: dict[Future[int], int] = {
            pool.submit(work, lo, min(lo + _CHUNK, n)): lo for lo in range(0, n, _CHUNK)}
        for fut in as_completed(futures):
            if fut.cancelled():
                continue
            exc = fut.exception()
            if exc is not None:
                errors.append((futures[fut], exc))
                for other in futures:
                    other.cancel()
                continue
            total += fut.result()
            bar.update(min(_CHUNK, n - futures[fut]))
    if errors:
        raise min(errors, key=lambda e: e[0])[1]
    return total


def load_anna(root: str | os.PathLike[str],
              folders: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
              modalities: str | ModalitySet = "RGB+G+N", progress: bool = True, *,
              workers: int | None = None) -> PatchSet:
    """Load ANNA patch folders (searched recursively) into one PatchSet.

    Args:
        root: the data root, e.g. ``data/full``; ``PatchSet.names`` are prefixes relative to it.
        folders: one folder or several, relative to ``root`` (e.g. ``["train"]``); samples
            come folder by folder, each sorted by path.
        modalities: what ``PatchSet.x`` stacks (all raw arrays are loaded regardless).
        progress: show a tqdm bar (only on a terminal).
        workers: reader threads (default: one per core this process may use).
    Returns:
        The raw patches (``normals_window``, ``fill_speckles``: ``recorded_extraction``).
        NaN and +-inf in the float files are set to 0 (= invalid); other values are kept
        bit for bit, and those outside their physical range
        (``anomalynav.data.modalities.invalid_raw``: depth 0..1000 m, points within
        1000 m, normals within 1), which ``PatchSet.x`` turns into 0 too, are counted in
        a warning that names the first sample holding one.
    Raises:
        InputError: naming the file or folder: missing folder, folder without samples, a
            sample missing one of its 8 files, an undecodable PNG, a PNG of the wrong kind
            (not 8-bit 3-channel colour / 4-channel float bytes) or not 32x32.
    """
    mods = ModalitySet.parse(modalities)
    root = Path(root)
    if isinstance(folders, (str, os.PathLike)):
        folders = [folders]
    prefixes = _find_samples(root, list(folders))
    n = len(prefixes)
    p = PATCH_SIZE
    rgb = np.empty((n, p, p, 3), np.uint8)
    depth = np.empty((n, p, p), np.float32)
    points = np.empty((n, p, p, 3), np.float32)
    normals = np.empty((n, p, p, 3), np.float32)

    def read(lo: int, hi: int) -> int:
        for i in range(lo, hi):
            pre = prefixes[i]
            rgb[i] = _read_png(pre + RGB_SUFFIX, 3)
            depth[i] = _read_png(pre + DEPTH_SUFFIX, 4).view("<f4")[..., 0]
            for k in range(3):
                points[i, ..., k] = _read_png(pre + POINTS_SUFFIXES[k], 4).view("<f4")[..., 0]
                normals[i, ..., k] = _read_png(pre + NORMALS_SUFFIXES[k], 4).view("<f4")[..., 0]
        bad = 0
        for kind, arr in (("depth", depth[lo:hi]), ("points", points[lo:hi]),
                          ("normals", normals[lo:hi])):
            arr[~np.isfinite(arr)] = 0.0
            mask = invalid_raw(kind, arr)
            if mask.any():
                bad += int(mask.sum())
                first = lo + int(np.flatnonzero(mask.reshape(hi - lo, -1).any(1))[0])
                with first_bad_lock:
                    first_bad.append(prefixes[first])
        return bad

    first_bad: list[str] = []
    first_bad_lock = threading.Lock()
    n_bad = _run_chunks(n, read, progress, "load_anna", workers)
    if n_bad:
        log.warning("%s: %d float values lie outside the physical range (depth 0..%g m, "
                    "points within %g m, normals within 1); the network sees them as invalid "
                    "(0)", min(first_bad), n_bad, MAX_RANGE_M, MAX_RANGE_M)
    names = tuple(Path(os.path.relpath(pre, root)).as_posix() for pre in prefixes)
    window, filled = recorded_extraction(root, folders)
    return PatchSet(rgb=rgb, depth=depth, points=points, normals=normals, names=names,
                    modalities=mods, normals_window=window, fill_speckles=filled)


def _float_png(arr: np.ndarray) -> np.ndarray:
    """(32, 32) floats -> (32, 32, 4) uint8: the raw little-endian float32 bytes."""
    return np.ascontiguousarray(arr, dtype="<f4").view(np.uint8).reshape(*arr.shape, 4)


def _imwrite(path: str, img: np.ndarray) -> None:
    """cv2.imwrite that raises instead of returning False."""
    try:
        ok = cv2.imwrite(path, img)
    except cv2.error as exc:
        raise InputError(f"cannot write PNG: {exc}", path) from exc
    if not ok:
        raise InputError("cannot write PNG (disk full or no permission?)", path)


def _write_samples(target: Path, patches: PatchSet, start: int, workers: int | None) -> None:
    def write(lo: int, hi: int) -> int:
        for i in range(lo, hi):
            pre = str(target / f"{start + i:05d}")
            # R,G,B handed to cv2 unswapped, as the public labeller did: imread gives R,G,B.
            _imwrite(pre + RGB_SUFFIX, np.ascontiguousarray(patches.rgb[i]))
            _imwrite(pre + DEPTH_SUFFIX, _float_png(patches.depth[i]))
            for k in range(3):
                _imwrite(pre + POINTS_SUFFIXES[k], _float_png(patches.points[i, ..., k]))
                _imwrite(pre + NORMALS_SUFFIXES[k], _float_png(patches.normals[i, ..., k]))
        return 0

    _run_chunks(len(patches), write, False, "write_anna", workers)


def _existing_counters(folder: Path) -> list[int]:
    """Numbers of the 5-digit-named samples directly in ``folder`` (the only possible clashes)."""
    numbers = []
    for entry in os.scandir(folder):
        for suffix in _ALL_SUFFIXES:
            stem = entry.name[: -len(suffix)]
            if entry.name.endswith(suffix) and len(stem) == 5 and stem.isdigit():
                numbers.append(int(stem))
                break
    return numbers


def write_anna(folder: str | os.PathLike[str], patches: PatchSet, start: int = 0, *,
               workers: int | None = None) -> list[str]:
    """Write ``patches`` as ANNA samples ``<start:05d>_rgb.png``, ... into ``folder``.

    The files are exactly what the authors' labeller wrote, so their loader (and
    ``load_anna``) read the same values back. IR is not written.

    Atomic: a new folder is written under a temporary name beside it and renamed when
    complete. An existing folder may only be added to: ``start`` must be past the highest
    5-digit sample number already in it; the new files are written into a hidden temporary
    folder inside it and moved in only when all are written (a failure while moving takes
    the moved ones out again).

    Returns:
        The prefix path of every written sample (``<folder>/<number>``), in order.
    Raises:
        InputError: ``start`` clashes with existing samples, the numbers would pass 99999,
            ``folder`` is a file, or a file cannot be written.
    """
    folder = Path(folder)
    n = len(patches)
    if start < 0 or start + n > _MAX_COUNTER:
        raise InputError(f"sample numbers {start}..{start + n - 1} do not fit the 5-digit "
                         f"names 00000..99999", folder)
    written = [str(folder / f"{start + i:05d}") for i in range(n)]
    if not folder.exists():
        with atomic_dir(folder) as tmp:
            _write_samples(tmp, patches, start, workers)
        return written
    if not folder.is_dir():
        raise InputError("exists and is not a folder", folder)
    existing = _existing_counters(folder)
    if existing and max(existing) >= start:
        top = max(existing)
        raise InputError(f"folder already holds samples up to {top:05d}; pass start={top + 1} "
                         "to add to it, or write to a new folder", folder)
    tmp = Path(tempfile.mkdtemp(prefix=".write_anna.", suffix=".tmp", dir=folder))
    moved: list[Path] = []
    try:
        _write_samples(tmp, patches, start, workers)
        for name in sorted(os.listdir(tmp)):
            dest = folder / name
            os.replace(tmp / name, dest)
            moved.append(dest)
    except BaseException:
        for dest in moved:
            with contextlib.suppress(OSError):
                dest.unlink()
        raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return written
