"""``build_validation_set``: a generated validation set that is hard in the ways real data is.

The simulator's demo data is too plain to choose a detector on (every method scores ~0.99
AUROC). This set mimics the real held-out test instead: training positives from one camera,
test patches from another camera, on ground materials never seen in training, under
shadows and five conditions, with low geometric hazards and visual hazards coloured like
the ground, and a person's label noise at hazard borders. Layout (written atomically)::

    manifest.json        format "anomalynav.validation": counts, cameras, worlds, materials
    train/pos/           n_train foothold patches of ``base`` sorties (camera A), sun
    train/summary.json   what was cut (extract format, so ``load_anna`` finds the window)
    <cond>/pos, neg/     n_test + n_test patches of a ``valsite`` sortie (camera B)
    <cond>/summary.json, patches.csv, labels.json   (extract output and its label file)

for cond in sun, twilight, rain, wet, fire. Training worlds: ``base`` seeds 1000 + 10 seed
+ k (the demo walks 0..2); the test world: ``valsite`` seed 5000 + seed, one site walked in
every condition (so conditions differ only by light and weather). Test positives are half
footholds, half "labelled" pixels like a person's; every negative is labelled. Labelled
centres lie 0.4-5 m away (``RANGE_M``), drawn round-robin over hazard classes (negatives) and
at the depths of the negatives (positives, so distance alone does not tell them apart);
``BORDER_SHARE`` of them
lie within ``BORDER_PX`` of a traversable/untraversable border, and every labelled centre
takes its label from the truth mask dilated or eroded by 1-3 px (seeded per frame), so
some border patches carry the wrong label, as a person's would.

Everything but the manifest's ``generation`` block is the same for the same arguments.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import shutil
import time
from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy import ndimage
from tqdm import tqdm

from anomalynav import __version__
from anomalynav.atomic import atomic_dir, check_replaceable
from anomalynav.cores import usable_cores
from anomalynav.data.anna import EXTRACT_FORMAT, write_anna
from anomalynav.data.patchset import PATCH_SIZE, PatchSet
from anomalynav.data.sortie import (
    HAZARD_NAMES,
    LABEL_TRAVERSABLE,
    LABEL_UNKNOWN,
    LABEL_UNTRAVERSABLE,
    Hazard,
    Sortie,
    read_sortie,
)
from anomalynav.errors import InputError
from anomalynav.pipeline.extract import (
    ExtractSettings,
    PatchSample,
    Selection,
    cut_sortie,
    extract_summary,
    plan_extract,
    write_extract,
)
from anomalynav.pipeline.labelfile import centre_bounds
from anomalynav.sim.conditions import CONDITIONS
from anomalynav.sim.materials import MATERIAL_NAMES
from anomalynav.sim.robot import Robot
from anomalynav.sim.simulate import WORLDS, SimSettings, simulate_sortie
from anomalynav.sim.world import build_world

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "SortieJob", "build_validation_set",
           "label_entries", "noisy_labels", "plan_jobs"]

FORMAT_NAME = "anomalynav.validation"
FORMAT_VERSION = 1
TRAIN_WORLD, TEST_WORLD = "base", "valsite"
#: Training worlds are base seeds TRAIN_WORLD_SEED + 10 * seed + k; the demo walks 0..2.
TRAIN_WORLD_SEED = 1000
#: The test world is valsite seed TEST_WORLD_SEED + seed.
TEST_WORLD_SEED = 5000
#: Sortie seeds (pitch, gait, noise) of training and test sorties.
TRAIN_SORTIE_SEED, TEST_SORTIE_SEED = 20_000, 30_000
#: Camera B's mount: (x, y, z) m in the body frame (camera A: the robot's default) and its
#: pitch range (camera A: the simulator's default 12-28 deg).
TEST_MOUNT = (0.40, 0.0, 0.30)
TEST_PITCH_DEG = (24.0, 36.0)
#: Foothold patches per training frame, about (sizes the training sorties, with a margin).
TRAIN_YIELD = 20.0
TRAIN_MARGIN = 1.3
#: Test frames per negative: one frame per this many negatives of a condition.
NEG_PER_FRAME = 10
#: Share of the test positives that are labelled pixels (the rest are footholds).
LABELLED_SHARE = 0.5
#: Labelled centres within BORDER_PX of a border (at camera B's native width; scaled with
#: the image) make up BORDER_SHARE of those drawn.
BORDER_PX = 8
BORDER_SHARE = 0.25
#: Labelled centres lie this far from the camera (m; depth holes take the depth of the
#: nearest valid pixel), about the range a navigation map uses.
RANGE_M = (0.4, 5.0)
#: A frame's truth mask is dilated or eroded by one of these radii (px) before labelling.
NOISE_PX = (1, 2, 3)
#: A labelled positive's depth is within this share of its paired negative's.
DEPTH_TOLERANCE = 0.15
_STREAM_NOISE, _STREAM_PICK, _STREAM_PAIR, _STREAM_PITCH = 41, 42, 43, 44


@dataclass(frozen=True)
class SortieJob:
    """One sortie of the set: what to simulate, and what to cut from it.

    Attributes:
        name: ``train_<k>`` or a condition name (the output folder of a test sortie).
        settings: the simulation. quota: positives to keep (a training sortie) or
            positives and negatives each (a test sortie).
        seed: seeds the cutting and labelling.
    """

    name: str
    settings: SimSettings
    quota: int
    seed: int

    @property
    def is_test(self) -> bool:
        """Whether this is a test sortie (labelled positives and negatives)."""
        return self.settings.world == TEST_WORLD


def _resolution(world: str, scale: float) -> tuple[int, int] | None:
    """Image size of a world's camera scaled by ``scale`` (None: native)."""
    if scale == 1.0:
        return None
    cam = WORLDS[world]
    return max(16, round(cam.width * scale)), max(16, round(cam.height * scale))


def plan_jobs(seed: int, n_train: int, n_test: int, *, scale: float = 1.0,
              frames: tuple[int, int] | None = None) -> list[SortieJob]:
    """The sorties of a set: training ones (sized from n_train), then one per condition.

    ``frames``: (per training sortie, per test sortie) instead of the sizes derived from
    the counts.
    """
    n_sorties = min(8, math.ceil(n_train / 750))  # 4 for 3000
    quotas = [n_train // n_sorties + (k < n_train % n_sorties) for k in range(n_sorties)]
    jobs = []
    for k, quota in enumerate(quotas):
        n_frames = frames[0] if frames else max(4, math.ceil(TRAIN_MARGIN * quota / TRAIN_YIELD))
        jobs.append(SortieJob(f"train_{k}", SimSettings(
            world=TRAIN_WORLD, condition="sun", frames=n_frames,
            seed=TRAIN_SORTIE_SEED + 10 * seed + k,
            world_seed=TRAIN_WORLD_SEED + 10 * seed + k,
            resolution=_resolution(TRAIN_WORLD, scale)), quota, seed * 100 + k))
    pitch_rng = np.random.default_rng([seed, _STREAM_PITCH])
    n_frames = frames[1] if frames else max(4, math.ceil(n_test / NEG_PER_FRAME))
    for c, cond in enumerate(CONDITIONS):
        jobs.append(SortieJob(cond, SimSettings(
            world=TEST_WORLD, condition=cond, frames=n_frames,
            seed=TEST_SORTIE_SEED + 10 * seed + c, world_seed=TEST_WORLD_SEED + seed,
            resolution=_resolution(TEST_WORLD, scale),
            pitch_deg=float(pitch_rng.uniform(*TEST_PITCH_DEG)), mount=TEST_MOUNT),
            n_test, seed * 100 + 50 + c))
    return jobs


# --------------------------------------------------------------------------------------------
# Labels like a person's: noisy borders, classes round-robin, positives at negatives' depths
# --------------------------------------------------------------------------------------------

def _disk(r: int) -> np.ndarray:
    """A disc of radius r pixels, for dilating and eroding masks."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def noisy_labels(label: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """A frame's label image as a hurried person draws it: the untraversable mask dilated
    (radius > 0) or eroded (< 0) by a random radius from ``NOISE_PX``; returns it and the
    radius. Unknown pixels (sky) stay unknown; erosion does not eat into hazards from it."""
    r = int(rng.choice(NOISE_PX)) * (1 if rng.random() < 0.5 else -1)
    bad = (label == LABEL_UNTRAVERSABLE).astype(np.uint8)
    unknown = label == LABEL_UNKNOWN
    if r > 0:
        mask = cv2.dilate(bad, _disk(r)) > 0
    else:
        mask = cv2.erode(bad | unknown.astype(np.uint8), _disk(-r)) > 0
    out = np.where(mask, LABEL_UNTRAVERSABLE, LABEL_TRAVERSABLE).astype(np.uint8)
    out[unknown] = LABEL_UNKNOWN
    return out, r


@dataclass
class _FrameDraws:
    """Labelled candidates of one frame: negatives (u, v, class, band, depth mm) and a pool
    of positives (u, v, band, depth mm), all int32 columns."""

    radius: int
    neg: np.ndarray
    pos: np.ndarray


def _draw(rng: np.random.Generator, idx: np.ndarray, band: np.ndarray, n: int) -> np.ndarray:
    """Up to n of ``idx``: at most BORDER_SHARE of n from where ``band`` holds, the rest
    from elsewhere (fewer when either runs out: the share stays what it is)."""
    in_band, off_band = idx[band[idx]], idx[~band[idx]]
    n_band = min(len(in_band), math.ceil(BORDER_SHARE * n))
    n_off = min(len(off_band), n - math.ceil(BORDER_SHARE * n))
    return rng.permutation(np.concatenate([rng.choice(in_band, n_band, replace=False),
                                           rng.choice(off_band, n_off, replace=False)]))


def _filled_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) int32 depth in mm, holes given the depth of the nearest valid pixel (all 0
    when no pixel is valid)."""
    valid = depth > 0
    if not valid.any():
        return np.zeros(depth.shape, np.int32)
    near = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    return np.rint(depth[near[0], near[1]] * 1000).astype(np.int32)


def _frame_draws(label: np.ndarray, hazard: np.ndarray, depth: np.ndarray,
                 rng: np.random.Generator, per_class: int) -> _FrameDraws:
    """Draw a frame's labelled candidates from its noisy labels (``noisy_labels``), centres
    within ``RANGE_M``."""
    noisy, radius = noisy_labels(label, rng)
    h, w = label.shape
    u_min, u_max, v_min, v_max = centre_bounds(w, h, PATCH_SIZE)
    mm = _filled_depth(depth)
    inside = (mm >= 1000 * RANGE_M[0]) & (mm <= 1000 * RANGE_M[1])
    inside[:v_min] = inside[v_max + 1:] = False
    inside[:, :u_min] = inside[:, u_max + 1:] = False
    flat_mm = mm.ravel()
    bad = label == LABEL_UNTRAVERSABLE
    good = label == LABEL_TRAVERSABLE
    reach = max(2, round(BORDER_PX * w / WORLDS[TEST_WORLD].width))  # scaled images
    band = ((cv2.dilate(bad.astype(np.uint8), _disk(reach)) > 0)
            & (cv2.dilate(good.astype(np.uint8), _disk(reach)) > 0) & (label != 0))
    flat_band = band.ravel()
    neg_idx = np.flatnonzero((inside & (noisy == LABEL_UNTRAVERSABLE)).ravel())
    neg = np.zeros((0, 5), np.int32)
    if len(neg_idx) and bad.any():
        # the class of a noisy negative: the hazard of the nearest truly untraversable pixel
        near = ndimage.distance_transform_edt(~bad, return_distances=False, return_indices=True)
        cls = hazard[near[0], near[1]].ravel()[neg_idx]
        picks = [_draw(rng, neg_idx[cls == c], flat_band, per_class)
                 for c in np.unique(cls).tolist()]
        pick = np.concatenate(picks)
        neg = np.column_stack([pick % w, pick // w, hazard[near[0], near[1]].ravel()[pick],
                               flat_band[pick], flat_mm[pick]]).astype(np.int32)
    pos_idx = np.flatnonzero((inside & (noisy == LABEL_TRAVERSABLE)).ravel())
    pool = _draw(rng, pos_idx, flat_band, min(len(pos_idx), 4000))
    pos = np.column_stack([pool % w, pool // w, flat_band[pool], flat_mm[pool]]
                          ).astype(np.int32)
    return _FrameDraws(radius=radius, neg=neg, pos=pos)


def _round_robin(groups: list[list[Any]], n: int) -> list[Any]:
    """Take one item from each group in turn (groups that run out are skipped), n at most."""
    out: list[Any] = []
    depth = 0
    while len(out) < n and any(depth < len(g) for g in groups):
        for g in groups:
            if depth < len(g) and len(out) < n:
                out.append(g[depth])
        depth += 1
    return out


def _pick_negatives(draws: list[_FrameDraws], n: int, rng: np.random.Generator
                    ) -> list[tuple[int, ...]]:
    """n negatives (frame position, u, v, class, band, depth mm), round-robin over classes
    and, within a class, over frames (in a random order)."""
    frame_rank = rng.permutation(len(draws))
    by_class: dict[int, list[list[tuple[int, ...]]]] = {}
    for f in np.argsort(frame_rank).tolist():
        for c in sorted(set(draws[f].neg[:, 2].tolist())):
            rows = draws[f].neg[draws[f].neg[:, 2] == c]
            by_class.setdefault(c, []).append([(f, *map(int, r)) for r in rows])
    classes = sorted(by_class)
    groups = [_round_robin(by_class[classes[k]], n) for k in rng.permutation(len(classes))]
    chosen = _round_robin(groups, n)
    if len(chosen) < n:
        raise RuntimeError(f"only {len(chosen)} untraversable centres for {n} negatives")
    return chosen


def _pair_positives(draws: list[_FrameDraws], negatives: list[tuple[int, ...]], n: int,
                    rng: np.random.Generator) -> list[tuple[int, int, int, int]]:
    """n labelled positives (frame position, u, v, band), each in the frame of a randomly
    chosen negative and at its depth (within DEPTH_TOLERANCE; any depth if none is), near a
    border with probability BORDER_SHARE."""
    used: set[tuple[int, int, int]] = set()
    out: list[tuple[int, int, int, int]] = []
    for k in rng.permutation(len(negatives)).tolist():
        if len(out) == n:
            break
        f, mm = negatives[k][0], negatives[k][5]
        pool = draws[f].pos
        if not len(pool):
            continue
        near = np.flatnonzero(np.abs(pool[:, 3] - mm) <= DEPTH_TOLERANCE * mm)
        side = int(rng.random() < BORDER_SHARE)  # 1: a centre near a border
        for cand in (near[pool[near, 2] == side], np.flatnonzero(pool[:, 2] == side)):
            free = [j for j in cand.tolist() if (f, pool[j, 0], pool[j, 1]) not in used]
            if free:
                j = free[int(rng.integers(len(free)))]
                used.add((f, int(pool[j, 0]), int(pool[j, 1])))
                out.append((f, int(pool[j, 0]), int(pool[j, 1]), int(pool[j, 2])))
                break
    if len(out) < n:
        raise RuntimeError(f"only {len(out)} traversable centres for {n} labelled positives")
    return out


def label_entries(sortie: Sortie, n_neg: int, n_pos: int, seed: int
                  ) -> tuple[list[list[int]], dict[str, Any]]:
    """A label file's ``[frame, u, v, label]`` entries for a test sortie (n_neg negatives,
    n_pos labelled positives; see the module docstring) and a description of them."""
    per_class = max(4, math.ceil(n_neg / max(len(sortie), 1)))
    draws = []
    for i in range(len(sortie)):
        frame = sortie.frame(i)
        if frame.label is None or frame.hazard is None:
            raise InputError("a test sortie needs label and hazard images", sortie.root)
        draws.append(_frame_draws(frame.label, frame.hazard, frame.depth,
                                  np.random.default_rng([seed, _STREAM_NOISE, i]), per_class))
    rng = np.random.default_rng([seed, _STREAM_PICK])
    negatives = _pick_negatives(draws, n_neg, rng)
    positives = _pair_positives(draws, negatives, n_pos, np.random.default_rng(
        [seed, _STREAM_PAIR]))
    idx = sortie.indices
    rows = ([[int(idx[f]), u, v, LABEL_UNTRAVERSABLE] for f, u, v, *_ in negatives]
            + [[int(idx[f]), u, v, LABEL_TRAVERSABLE] for f, u, v, _ in positives])
    info = {"noise_radius_px": {str(int(idx[f])): d.radius for f, d in enumerate(draws)},
            "neg_in_border_band": sum(n[4] for n in negatives),
            "pos_in_border_band": sum(b for *_, b in positives),
            "neg_by_nearest_hazard": {HAZARD_NAMES[c]: sum(1 for n in negatives if n[3] == c)
                                      for c in sorted({n[3] for n in negatives})}}
    return rows, info


# --------------------------------------------------------------------------------------------
# One sortie: simulate, cut, keep what the set needs
# --------------------------------------------------------------------------------------------

@dataclass
class JobResult:
    """What a sortie gave: training positives (and how many were cut), or the test
    folder's summary."""

    name: str
    positives: list[PatchSample] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    n_cut: int = 0


def _train_job(job: SortieJob, sortie: Sortie) -> JobResult:
    """Cut a training sortie's foothold patches and keep ``quota`` of them at random."""
    plan = plan_extract(sortie, ExtractSettings(seed=job.seed))
    cuts = cut_sortie(sortie, plan, ExtractSettings(seed=job.seed))
    if len(cuts.positives) < job.quota:
        raise RuntimeError(f"training sortie {job.name} gave {len(cuts.positives)} positives, "
                           f"fewer than the {job.quota} wanted; give it more frames")
    kept = sorted(cuts.positives, key=lambda s: s.pick)[:job.quota]
    kept.sort(key=lambda s: (s.frame, s.foothold, s.v, s.u))
    return JobResult(job.name, positives=kept, n_cut=len(cuts.positives))


def _test_job(job: SortieJob, sortie: Sortie, work: Path, dest: Path) -> JobResult:
    """Label a test sortie, cut it and write ``dest/<name>`` (an extract output)."""
    n_lab = round(LABELLED_SHARE * job.quota)
    rows, info = label_entries(sortie, job.quota, n_lab, job.seed)
    labels = work / f"{job.name}_labels.json"
    labels.write_text(json.dumps(rows) + "\n", encoding="utf-8")
    settings = ExtractSettings(negatives=str(labels), seed=job.seed)
    plan = plan_extract(sortie, settings)
    cuts = cut_sortie(sortie, plan, settings)
    labelled = [s for s in cuts.positives if s.source == "labels"]
    feet = sorted((s for s in cuts.positives if s.source == "foothold"), key=lambda s: s.pick)
    n_feet = job.quota - len(labelled)
    if len(feet) < n_feet or len(cuts.negatives) != job.quota:
        raise RuntimeError(f"test sortie {job.name} gave {len(feet)} foothold positives and "
                           f"{len(cuts.negatives)} negatives for {job.quota} each")
    positives = feet[:n_feet] + labelled
    positives.sort(key=lambda s: (s.frame, s.source, s.foothold, s.v, s.u))
    negatives = sorted(cuts.negatives, key=lambda s: (s.frame, s.v, s.u))
    selection = Selection(positives=positives, negatives=negatives)
    summary = extract_summary(sortie, plan, cuts, selection, settings)
    summary["sortie"] = job.name
    summary["options"]["negatives"] = "labels.json"
    wrong = {"pos": sum(s.gt_label != LABEL_TRAVERSABLE for s in labelled),
             "neg": sum(s.gt_label != LABEL_UNTRAVERSABLE for s in negatives)}
    summary["validation"] = {**info, "wrong_labels": wrong}
    write_extract(dest / job.name, sortie, selection, summary)
    shutil.copyfile(labels, dest / job.name / "labels.json")
    return JobResult(job.name, summary=summary)


def run_job(job: SortieJob, work: Path, dest: Path) -> JobResult:
    """Simulate one sortie in ``work`` and cut it (test sorties write ``dest/<name>``); the
    sortie itself is removed afterwards."""
    t0 = time.perf_counter()
    path = work / f"sortie_{job.name}"
    simulate_sortie(path, job.settings, progress=False)
    try:
        sortie = read_sortie(path)
        result = _test_job(job, sortie, work, dest) if job.is_test else _train_job(job, sortie)
    finally:
        shutil.rmtree(path, ignore_errors=True)
    result.seconds = time.perf_counter() - t0
    return result


# --------------------------------------------------------------------------------------------
# The set
# --------------------------------------------------------------------------------------------

def _write_train(folder: Path, results: list[JobResult]) -> int:
    """Write the training positives (ANNA layout) with their patches.csv and summary.json."""
    samples = [s for r in results for s in r.positives]
    names = [r.name for r in results for _ in r.positives]
    patches = PatchSet(rgb=np.stack([s.rgb for s in samples]),
                       depth=np.stack([s.depth for s in samples]),
                       points=np.stack([s.points for s in samples]),
                       normals=np.stack([s.normals for s in samples]),
                       names=tuple(f"{n}_{s.frame}_{s.u}_{s.v}"
                                   for n, s in zip(names, samples, strict=True)))
    write_anna(folder / "pos", patches)
    lines = ["sample,sortie,frame,u,v,foothold,z_proj,z_measured"]
    lines += [f"pos/{k:05d},{n},{s.frame},{s.u},{s.v},{s.foothold},{s.z_proj:.6g},"
              f"{s.z_measured:.6g}" for k, (n, s) in enumerate(zip(names, samples, strict=True))]
    (folder / "patches.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    summary = {"format": EXTRACT_FORMAT, "version": 1, "sortie": "several (see sorties)",
               "options": {"negatives": None, "window": ExtractSettings().window,
                           "fill_speckles": True,
                           "rules": ExtractSettings().rules.as_dict()},
               "counts": {"pos": len(samples), "neg": 0},
               "sorties": {r.name: {"cut": r.n_cut, "kept": len(r.positives)}
                           for r in results}}
    (folder / "summary.json").write_text(json.dumps(summary, indent=2) + "\n",
                                         encoding="utf-8")
    return len(samples)


def _materials(kind: str, seeds: list[int], hazards: bool = False) -> list[str]:
    """Names of the materials of the traversable cells (or, with ``hazards``, the hazard
    cells) in the worlds of a kind and seeds."""
    used: set[int] = set()
    for s in seeds:
        truth = build_world(kind, s).truth
        cells = (truth.hazard != Hazard.NONE) if hazards else (truth.hazard == Hazard.NONE)
        used |= set(np.unique(truth.material[cells]).tolist())
    return [MATERIAL_NAMES[m] for m in sorted(used)]


def _camera(job: SortieJob) -> dict[str, Any]:
    """A job's camera: model, size, intrinsics, mount and pitch."""
    cam, st = job.settings.camera, job.settings
    mount = st.mount if st.mount is not None else Robot().mount
    return {**cam.as_dict(), "width": cam.width, "height": cam.height, "fx": cam.fx,
            "fy": cam.fy, "mount_m": list(mount),
            "mount_height_m": round(Robot().body_height + mount[2], 3),
            "pitch_deg": st.pitch_deg if st.pitch_deg is not None else "12..28 (per sortie)"}


def _manifest(seed: int, jobs: list[SortieJob], counts: dict[str, int],
              tests: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The manifest.json of a set (without its ``generation`` block)."""
    train = [j for j in jobs if not j.is_test]
    test = [j for j in jobs if j.is_test]
    train_seeds = [j.settings.world_seed_used for j in train]
    test_seeds = sorted({j.settings.world_seed_used for j in test})
    return {
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "seed": seed,
        "anomalynav_version": __version__, "counts": counts,
        "cameras": {"train": _camera(train[0]),
                    "test": {**_camera(test[0]),
                             "pitch_deg": {j.name: round(float(j.settings.pitch_deg or 0), 2)
                                           for j in test}}},
        "worlds": {"train": {"kind": TRAIN_WORLD, "seeds": train_seeds, "condition": "sun"},
                   "test": {"kind": TEST_WORLD, "seeds": test_seeds,
                            "conditions": [j.name for j in test]}},
        "sorties": [{"name": j.name, "world": j.settings.world,
                     "world_seed": j.settings.world_seed_used,
                     "condition": j.settings.condition, "seed": j.settings.seed,
                     "frames": j.settings.frames} for j in jobs],
        "materials": {"train_ground": _materials(TRAIN_WORLD, train_seeds),
                      "test_ground": _materials(TEST_WORLD, test_seeds),
                      "test_hazards": _materials(TEST_WORLD, test_seeds, hazards=True)},
        "labels": {"labelled_share_of_test_pos": LABELLED_SHARE, "border_px": BORDER_PX,
                   "border_share": BORDER_SHARE, "noise_px": list(NOISE_PX),
                   "range_m": list(RANGE_M), "depth_tolerance": DEPTH_TOLERANCE},
        "test": {name: {"neg_by_hazard": t["counts"]["neg_by_hazard"],
                        "pos_by_source": t["counts"]["pos_by_source"],
                        "wrong_labels": t["validation"]["wrong_labels"]}
                 for name, t in tests.items()},
    }


def _run_all(jobs: list[SortieJob], work: Path, dest: Path, workers: int,
             progress: bool) -> Iterator[JobResult]:
    """Run the jobs (on ``workers`` processes when > 1) and yield results as they finish."""
    bar = tqdm(total=len(jobs), desc="validation set", unit="sortie",
               disable=None if progress else True)
    try:
        if workers <= 1:
            for job in jobs:
                bar.set_postfix_str(job.name)
                yield run_job(job, work, dest)
                bar.update()
            return
        ctx = multiprocessing.get_context("spawn")  # no fork of a process with threads
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures: list[Future[JobResult]] = [pool.submit(run_job, j, work, dest)
                                                for j in jobs]
            try:
                for fut in as_completed(futures):
                    result = fut.result()
                    bar.set_postfix_str(result.name)
                    bar.update()
                    yield result
            finally:
                for fut in futures:
                    fut.cancel()
    finally:
        bar.close()


def _check_args(seed: int, n_train: int, n_test: int, scale: float, workers: int | None
                ) -> None:
    """InputError for a bad argument of ``build_validation_set``."""
    for name, value, lo, hi in (("seed", seed, 0, 10**6), ("n_train", n_train, 2, 99_999),
                                ("n_test", n_test, 2, 99_999)):
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise InputError(f"{name} must be an integer from {lo} to {hi}, got {value!r}")
    if not (isinstance(scale, int | float) and 0.1 <= scale <= 1.0):
        raise InputError(f"scale must be between 0.1 and 1, got {scale!r}")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise InputError(f"workers must be a positive integer, got {workers!r}")


def build_validation_set(out: Path, *, seed: int = 0, n_train: int = 3000, n_test: int = 300,
                         progress: bool = True, scale: float = 1.0,
                         frames: tuple[int, int] | None = None,
                         workers: int | None = None) -> Path:
    """Build the validation set into ``out`` (atomically; see the module docstring).

    Args:
        seed: the set's seed (worlds, sorties, labels); the same seed gives the same files.
        n_train: training positives; n_test: positives and negatives per condition.
        progress: show a progress bar over the sorties.
        scale: image scale of both cameras (< 1 only for quick tests).
        frames: (per training sortie, per test sortie) frames instead of the default sizes.
        workers: processes simulating sorties at once (default: up to 2 CPUs).
    Returns ``out``. Raises InputError for bad arguments or an ``out`` that is something
    else than a validation set.
    """
    out = Path(out)
    _check_args(seed, n_train, n_test, scale, workers)
    check_replaceable(out, "manifest.json", FORMAT_NAME, "a validation set")
    t0, load0 = time.perf_counter(), list(os.getloadavg())
    jobs = plan_jobs(seed, n_train, n_test, scale=scale, frames=frames)
    n_workers = workers or max(1, min(2, usable_cores()))
    with atomic_dir(out) as tmp:
        work = tmp / ".work"
        work.mkdir()
        results = {r.name: r for r in _run_all(jobs, work, tmp, n_workers, progress)}
        shutil.rmtree(work)
        train = [results[j.name] for j in jobs if not j.is_test]
        counts = {"train/pos": _write_train(tmp / "train", train)}
        tests = {j.name: results[j.name].summary for j in jobs if j.is_test}
        for name, summary in tests.items():
            counts[f"{name}/pos"] = summary["counts"]["pos"]
            counts[f"{name}/neg"] = summary["counts"]["neg"]
        manifest = _manifest(seed, jobs, counts, tests)
        manifest["generation"] = {
            "wall_time_s": round(time.perf_counter() - t0, 1), "workers": n_workers,
            "cpu_count": os.cpu_count(), "load_average_at_start": load0,
            "load_average_at_end": list(os.getloadavg()),
            "sortie_seconds": {r.name: round(r.seconds, 1) for r in results.values()}}
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n",
                                           encoding="utf-8")
    return out
