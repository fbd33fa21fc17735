"""The generated validation set (``anomalynav.sim.validation``) and the materials it adds."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from anomalynav.data.sortie import LABEL_TRAVERSABLE, LABEL_UNKNOWN, LABEL_UNTRAVERSABLE
from anomalynav.errors import InputError
from anomalynav.sim.conditions import CONDITIONS
from anomalynav.sim.materials import Mat, texture_bank
from anomalynav.sim.validation import (
    FORMAT_NAME,
    build_validation_set,
    noisy_labels,
    plan_jobs,
    run_job,
)
from anomalynav.sim.world import build_world
from anomalynav.sim.world_valsite import VAL_GROUND

#: sha256 of the texels and scales of the first 15 materials, computed before the validation
#: materials were appended (they must never change: the demo's numbers depend on them).
OLD_TEXTURES_SHA256 = "64a33c306cefcd314fe9c192e11dfe05cf9be5d269715d2992990e72602a940e"
TINY = {"n_train": 20, "n_test": 10, "scale": 0.25, "frames": (4, 5), "workers": 1,
        "progress": False}


def test_old_materials_textures_are_unchanged() -> None:
    bank = texture_bank()
    h = hashlib.sha256()
    for m in list(Mat)[:15]:
        h.update(bank.texels[bank.offset[m, 0]:bank.offset[m + 1, 0]].tobytes())
        h.update(np.float32(bank.scale[m]).tobytes())
    assert h.hexdigest() == OLD_TEXTURES_SHA256
    assert Mat.METAL == 14 and Mat.REGOLITH == 15  # new materials are appended


def test_noisy_labels_move_only_the_border() -> None:
    label = np.full((40, 60), LABEL_TRAVERSABLE, np.uint8)
    label[10:30, 20:40] = LABEL_UNTRAVERSABLE
    label[:3] = LABEL_UNKNOWN
    for s in range(6):
        noisy, r = noisy_labels(label, np.random.default_rng(s))
        assert 1 <= abs(r) <= 3
        assert (noisy[:3] == LABEL_UNKNOWN).all()
        changed = noisy != label
        assert changed.any()
        assert not changed[:7].any() and not changed[14:26, 24:36].any()  # interiors kept


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_validation_set(tmp_path_factory.mktemp("val") / "set", seed=0, **TINY)


def test_tiny_set_layout_and_counts(tiny_set: Path) -> None:
    manifest = json.loads((tiny_set / "manifest.json").read_text())
    assert manifest["format"] == FORMAT_NAME and manifest["seed"] == 0
    assert len(list((tiny_set / "train" / "pos").glob("*_rgb.png"))) == 20
    assert manifest["counts"]["train/pos"] == 20
    for cond in CONDITIONS:
        for cls in ("pos", "neg"):
            files = sorted((tiny_set / cond / cls).glob("*"))
            assert len([f for f in files if f.name.endswith("_rgb.png")]) == 10
            assert len(files) == 10 * 8  # rgb, depth, 3 points, 3 normals
            assert manifest["counts"][f"{cond}/{cls}"] == 10
    assert manifest["cameras"]["train"]["name"] != manifest["cameras"]["test"]["name"]


def test_tiny_set_is_deterministic(tiny_set: Path, tmp_path: Path) -> None:
    job = plan_jobs(0, TINY["n_train"], TINY["n_test"], scale=TINY["scale"],
                    frames=TINY["frames"])[-1]
    work = tmp_path / "work"
    work.mkdir()
    run_job(job, work, tmp_path)
    for name in ("neg/00003_rgb.png", "pos/00007_normals_z.png", "labels.json"):
        assert (tmp_path / job.name / name).read_bytes() == (tiny_set / job.name / name
                                                             ).read_bytes()


def test_test_ground_never_seen_in_training(tiny_set: Path) -> None:
    manifest = json.loads((tiny_set / "manifest.json").read_text())
    train, test = manifest["materials"]["train_ground"], manifest["materials"]["test_ground"]
    assert train and test and not set(train) & set(test)
    assert set(test) <= {m.name.lower() for m in VAL_GROUND}
    worlds = manifest["worlds"]
    (train_seed,), (test_seed,) = worlds["train"]["seeds"], worlds["test"]["seeds"]
    base = build_world("base", train_seed).truth  # cached: the build made these worlds
    assert not set(np.unique(base.material).tolist()) & {int(m) for m in VAL_GROUND}
    val = build_world("valsite", test_seed).truth
    ground = set(np.unique(val.material[val.hazard == 0]).tolist())
    assert ground <= {int(m) for m in VAL_GROUND}


@pytest.mark.parametrize("bad", [{"n_train": 0}, {"n_test": 1.5}, {"seed": -1},
                                 {"scale": 2.0}, {"workers": 0}])
def test_bad_arguments_are_input_errors(tmp_path: Path, bad: dict[str, object]) -> None:
    with pytest.raises(InputError):
        build_validation_set(tmp_path / "set", **bad)  # type: ignore[arg-type]


def test_refuses_to_replace_something_else(tmp_path: Path) -> None:
    (tmp_path / "set").mkdir()
    (tmp_path / "set" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not a validation set"):
        build_validation_set(tmp_path / "set", **TINY)
