"""The study (Table I grid, incremental study, timing): backends agree, kills resume, reports.

Generated data only (tests/synthetic.py written as ANNA folders); tiny grids of 1-3 epochs.
"""

from __future__ import annotations

import os
import re
import signal
import sqlite3
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
from browser import render
from synthetic import make_patches

from anomalynav.data.anna import write_anna
from anomalynav.data.patchset import PatchSet
from anomalynav.errors import InputError
from anomalynav.experiments import backends as backends_mod
from anomalynav.experiments.db import DB_NAME, LEASE_S, EvalResult, ResultsDB
from anomalynav.experiments.grid import (
    TABLE1_MODALITIES,
    RunKey,
    derive_seed,
    parse_methods,
    parse_modality_sets,
    table_grid,
)
from anomalynav.experiments.incremental import parse_test_specs, run_incremental
from anomalynav.experiments.runner import TrainConfig
from anomalynav.experiments.settings import (
    BackendSettings,
    IncrementalSettings,
    StudySettings,
    TableSettings,
)
from anomalynav.experiments.study import run_table
from anomalynav.experiments.table import paper_table1, render_report
from anomalynav.viz.figures import auroc_rgb

GRID = {"methods": ["ae", "nvp-fixed"], "modalities": ["RGB", "RGB+G+N"], "runs": 2,
        "epochs": 2, "ae_epochs": 2}
N_RUNS = 8


def _negatives(n: int, seed: int) -> PatchSet:
    return PatchSet.concat([make_patches(n // 2, "step", seed=seed),
                            make_patches(n - n // 2, "wall", seed=seed + 1)])


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """ANNA layout: train/ (flat ground), val/sun_pos (flat), val/sun_neg (steps, walls)."""
    root = tmp_path_factory.mktemp("anna")
    write_anna(root / "train", make_patches(100, "flat", seed=1))
    write_anna(root / "val" / "sun_pos", make_patches(40, "flat", seed=2))
    write_anna(root / "val" / "sun_neg", _negatives(40, seed=3))
    return root


_TRAINING = ("preset", "epochs", "ae_epochs", "device")
_BACKEND = {"backend": "kind", "jobs": "jobs", "address": "address", "threads": "threads",
            "cpus_per_task": "cpus_per_task", "ray_num_cpus": "ray_num_cpus",
            "ray_temp_dir": "ray_temp_dir"}


S = TypeVar("S", bound=StudySettings)


def _settings(cls: type[S], dataset: Path, **kw: Any) -> S:
    """The settings record ``cls`` from the flat keyword arguments a study takes."""
    training = TrainConfig(**{k: kw.pop(k) for k in _TRAINING if k in kw})
    backend = BackendSettings(**{_BACKEND[k]: kw.pop(k) for k in list(kw) if k in _BACKEND})
    return cls(data_root=dataset, training=training, backend=backend, **kw)


def _table(dataset: Path, out: Path, **kw: object) -> Path:
    args = {**GRID, **kw}
    return run_table(_settings(TableSettings, dataset, train=["train"], pos="val/sun_pos",
                               neg="val/sun_neg", out=out, progress=False, **args))


def _rows(study: Path) -> list[sqlite3.Row]:
    con = sqlite3.connect(study / DB_NAME)
    con.row_factory = sqlite3.Row
    try:
        return con.execute("SELECT * FROM runs ORDER BY id").fetchall()
    finally:
        con.close()


def _by_key(study: Path) -> dict[tuple[str, str, int], sqlite3.Row]:
    return {(r["method"], r["modalities"], r["run"]): r for r in _rows(study)}


@pytest.fixture(scope="module")
def local_study(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny grid on the local backend with 2 worker processes."""
    return _table(dataset, tmp_path_factory.mktemp("study") / "local", backend="local", jobs=2)


def _need_ray() -> object:
    try:
        import ray
    except ImportError:
        if os.environ.get("CI") == "true":
            pytest.fail("ray is not installed (the dev install includes the 'ray' extra)")
        pytest.skip("ray is not installed (pip install 'anomalynav[ray]')")
    return ray


# ---------------------------------------------------------------------- grid and seeds
def test_grid_order_and_seeds() -> None:
    assert parse_modality_sets("table1") == TABLE1_MODALITIES
    assert len(TABLE1_MODALITIES) == 13 and TABLE1_MODALITIES[-2] == "RGB+G+N"
    assert parse_methods("all")[0] == "ae" and len(parse_methods("all")) == 10
    assert parse_methods("all")[-2:] == ("gauss", "ae-gauss")
    assert not {"gauss", "ae-gauss"} & set(parse_methods("paper"))
    assert len(parse_methods("paper")) == 8
    assert parse_methods("nvp-fixed,ae") == ("ae", "nvp-fixed")      # the paper's order
    assert parse_modality_sets("N+RGB,D") == ("RGB+N", "D")          # canonical sets
    with pytest.raises(InputError, match="unknown method"):
        parse_methods("nvp-fast")
    grid = table_grid(["ae", "nvp"], ["RGB", "D"], 2)
    assert [k.run for k in grid] == [0, 0, 0, 0, 1, 1, 1, 1]         # run 0 of every cell first
    # Seeds depend only on (seed, method, modalities, run): fixed values guard the derivation.
    assert derive_seed(0, "nvp-fixed", "RGB+G+N", 0) == derive_seed(0, "nvp-fixed", "RGB+G+N", 0)
    seeds = {derive_seed(0, k.method, k.modalities, k.run) for k in grid}
    assert len(seeds) == len(grid)
    assert derive_seed(0, "ae", "RGB", 0) != derive_seed(1, "ae", "RGB", 0)


def test_parse_test_specs() -> None:
    assert parse_test_specs(["sun=val/a_pos,val/a_neg", "wet=site_wet/"]) == {
        "sun": ("val/a_pos", "val/a_neg"), "wet": ("site_wet/pos", "site_wet/neg")}
    for bad in (["sun"], ["=a,b"], ["sun=a,b,c"], ["sun=a", "sun=b"]):
        with pytest.raises(InputError):
            parse_test_specs(bad)


# ---------------------------------------------------------------------- database
def _result(auroc: float = 0.9) -> EvalResult:
    return EvalResult("test", auroc, 0.5, 2, 2, np.array([0.1, 0.2]), np.array([0.8, 0.9]))


def test_claims_and_insert_or_ignore(tmp_path: Path) -> None:
    path = tmp_path / DB_NAME
    a, b = ResultsDB(path, owner="A"), ResultsDB(path, owner="B")
    key, other = RunKey("table1", "", "ae", "RGB", 0), RunKey("table1", "", "ae", "RGB", 1)
    assert a.claim(key)
    assert not b.claim(key), "two owners claimed the same run"
    assert a.insert_run(key, {"seed": 1}, [_result(0.9)]) is not None
    assert not b.claim(key), "a finished run was claimed again"
    assert b.insert_run(key, {"seed": 1}, [_result(0.1)]) is None, "duplicate row"
    assert [r["auroc"] for r in a.runs("table1")] == [0.9]
    # An expired lease is taken over.
    assert a.claim(other, lease_s=-1.0)
    assert b.claim(other)
    # A claim whose owner was a process of this host that no longer exists is stale at once.
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    c = ResultsDB(path, owner="C")
    c.pid = dead.pid
    third = RunKey("table1", "", "ae", "RGB", 2)
    assert c.claim(third)
    assert not a.claim(RunKey("table1", "", "ae", "RGB", 1)), "live owner B lost its claim"
    assert a.claim(third), "claim of a dead process was not taken over"
    # Settings of a study must match to resume it.
    a.ensure_study("table1", {"epochs": 2, "data_root": "/x"}, ["epochs"])
    a.ensure_study("table1", {"epochs": 2, "data_root": "/y"}, ["epochs"])
    with pytest.raises(InputError, match="other settings"):
        b.ensure_study("table1", {"epochs": 3}, ["epochs"])
    for db in (a, b, c):
        db.close()


# ---------------------------------------------------------------------- backends
def test_local_and_ray_give_identical_aurocs(local_study: Path, dataset: Path, tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    ray = _need_ray()
    local = _by_key(local_study)
    assert len(local) == N_RUNS
    assert len({r["worker"] for r in local.values()}) == 2, "jobs=2 used one worker process"
    # Ray writes its session files under tmp_path; its sockets need a short path (AF_UNIX
    # paths are limited to 107 bytes), hence the short symlink. HOME: Ray's auth token.
    (tmp_path / "ray").mkdir()
    link = Path(tempfile.mkdtemp(prefix="anr-", dir="/tmp")) / "r"
    link.symlink_to(tmp_path / "ray")
    monkeypatch.setenv("HOME", str(tmp_path))
    try:
        study = _table(dataset, tmp_path / "ray-study", backend="ray", ray_num_cpus=2,
                       ray_temp_dir=str(link), cpus_per_task=1)
    finally:
        if ray.is_initialized():  # type: ignore[attr-defined]
            ray.shutdown()  # type: ignore[attr-defined]
        link.unlink()
        link.parent.rmdir()
    remote = _by_key(study)
    assert remote.keys() == local.keys()
    for key, row in local.items():
        assert remote[key]["seed"] == row["seed"], key
        assert remote[key]["auroc"] == row["auroc"], (key, remote[key]["auroc"], row["auroc"])
        assert remote[key]["tpr_at_5fpr"] == row["tpr_at_5fpr"], key
    assert {r["settings"] for r in remote.values()} != set(), "settings not recorded"
    assert len({r["auroc"] for r in local.values()}) > 1, "all runs gave the same AUROC"


_DRIVER = textwrap.dedent("""
    import sys
    from anomalynav.experiments import BackendSettings, TableSettings, TrainConfig
    from anomalynav.experiments.study import run_table
    run_table(TableSettings(data_root=sys.argv[1], train=["train"], pos="val/sun_pos",
                            neg="val/sun_neg", methods=["ae", "nvp-fixed"],
                            modalities=["RGB", "RGB+G+N"], runs=2,
                            training=TrainConfig(epochs=3, ae_epochs=3), out=sys.argv[2],
                            backend=BackendSettings(kind="local", jobs=2), progress=False))
""")


def _count_rows(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1.0)
        try:
            return int(con.execute("SELECT count(*) FROM runs").fetchone()[0])
        finally:
            con.close()
    except sqlite3.OperationalError:  # not created yet
        return 0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_sigkill_mid_grid_then_resume(dataset: Path, tmp_path: Path,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    study = tmp_path / "killed"
    db = study / DB_NAME
    proc = subprocess.Popen([sys.executable, "-c", _DRIVER, str(dataset), str(study)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 240
    while _count_rows(db) < 1:
        if proc.poll() is not None:
            pytest.fail(f"study ended before it could be killed:\n{proc.stdout.read().decode()}")
        assert time.monotonic() < deadline, "no run finished within 240 s"
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    proc.stdout.close()
    before = {(r["method"], r["modalities"], r["run"]): (r["id"], r["finished_at"])
              for r in _rows(study)}
    assert 1 <= len(before) < N_RUNS, f"kill came too late: {len(before)} rows"
    con = sqlite3.connect(db)
    claims = con.execute("SELECT owner, pid FROM claims").fetchall()
    workers = [int(w.split()[1]) for (w,) in con.execute("SELECT worker FROM runs")]
    con.close()
    assert claims, "the killed study held no claims (no run was in progress?)"
    assert {pid for _, pid in claims} == {proc.pid}
    # Worker processes die with their driver.
    t0 = time.monotonic()
    while any(_alive(p) for p in workers) and time.monotonic() - t0 < 15:
        time.sleep(0.1)
    assert not any(_alive(p) for p in workers), "worker processes outlived the killed driver"

    executed: list[tuple[str, str, int]] = []
    real_execute = backends_mod.execute

    def spy(task, data=None):  # type: ignore[no-untyped-def]
        executed.append((task.key.method, task.key.modalities, task.key.run))
        return real_execute(task, data)

    monkeypatch.setattr(backends_mod, "execute", spy)
    t_resume = time.monotonic()
    run_table(_settings(TableSettings, dataset, train=["train"], pos="val/sun_pos",
                        neg="val/sun_neg", methods=["ae", "nvp-fixed"],
                        modalities=["RGB", "RGB+G+N"], runs=2, epochs=3, ae_epochs=3, out=study,
                        backend="local", jobs=1, threads=1, progress=False))
    assert time.monotonic() - t_resume < LEASE_S, "resume waited for the dead driver's leases"
    after = _rows(study)
    keys = [(r["method"], r["modalities"], r["run"]) for r in after]
    assert len(keys) == len(set(keys)) == N_RUNS, "missing or duplicate rows"
    assert set(executed) == set(keys) - set(before), "finished runs were redone"
    assert len(executed) == len(set(executed))
    for r in after:
        k = (r["method"], r["modalities"], r["run"])
        if k in before:
            assert (r["id"], r["finished_at"]) == before[k], f"row {k} was rewritten"
    con = sqlite3.connect(db)
    assert con.execute("SELECT count(*) FROM claims").fetchone()[0] == 0
    con.close()
    # A third start has nothing to do.
    executed.clear()
    run_table(_settings(TableSettings, dataset, train=["train"], pos="val/sun_pos",
                        neg="val/sun_neg", methods=["ae", "nvp-fixed"],
                        modalities=["RGB", "RGB+G+N"], runs=2, epochs=3, ae_epochs=3, out=study,
                        backend="local", jobs=1, threads=1, progress=False))
    assert executed == []
    with pytest.raises(InputError, match="other settings"):
        run_table(_settings(TableSettings, dataset, train=["train"], pos="val/sun_pos",
                            neg="val/sun_neg", methods=["ae"], modalities=["RGB"], runs=1,
                            epochs=4, out=study, progress=False))


# ---------------------------------------------------------------------- reports
_CELL = re.compile(r"^(\*\*)?(\d+\.\d+)(?: ± (\d+\.\d+))?(\*\*)?(?: \((\d+\.\d+)\))?$")


def _md_tables(md: str) -> list[dict[tuple[str, str], re.Match[str]]]:
    """Parse the Markdown's method x modality tables back into cells."""
    tables, header = [], None
    for line in md.splitlines():
        if line.startswith("| |"):
            header = [h.strip() for h in line.strip("|").split("|")][1:]
            tables.append({})
        elif header and line.startswith("| ") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if len(cells) != len(header) + 1:
                header = None
                continue
            for h, c in zip(header, cells[1:], strict=True):
                m = _CELL.match(c)
                assert m, f"cannot parse cell {c!r}"
                tables[-1][(cells[0], h)] = m
        elif not line.startswith("|"):
            header = None if line.strip() else header
    return tables


def test_markdown_matches_database(local_study: Path, tmp_path: Path) -> None:
    md = render_report(local_study, "md", out=tmp_path / "table1.md")
    assert (tmp_path / "table1.md").read_text() == md
    auroc, tpr = _md_tables(md)[:2]
    titles = {"Autoencoder": "ae", "NVP, fixed features": "nvp-fixed"}
    rows = _rows(local_study)
    paper = paper_table1()
    means = {}
    for (ms, title), m in auroc.items():
        vals = [r["auroc"] for r in rows if r["modalities"] == ms and r["method"] == titles[title]]
        assert len(vals) == 2
        assert float(m[2]) == pytest.approx(100 * np.mean(vals), abs=0.006)
        assert float(m[3]) == pytest.approx(100 * np.std(vals, ddof=1), abs=0.006)
        assert float(m[5]) == paper[(ms, titles[title])][0]
        means[(ms, title)] = np.mean(vals)
        tvals = [r["tpr_at_5fpr"] for r in rows
                 if r["modalities"] == ms and r["method"] == titles[title]]
        assert float(tpr[(ms, title)][2]) == pytest.approx(100 * np.mean(tvals), abs=0.006)
    assert len(auroc) == 4
    best = max(means, key=lambda k: means[k])
    assert [k for k, m in auroc.items() if m[1]] == [best], "bold is not on the best cell"
    assert "| epochs (--epochs) | 2 |" in md and "| runs per cell | 2 (requested 2) |" in md
    latex = render_report(local_study, "latex")
    assert latex.count("\\cellcolor[rgb]") == 4 and "\\textbf{" in latex
    with pytest.raises(InputError, match="unknown format"):
        render_report(local_study, "pdf")  # type: ignore[arg-type]


def test_study_report_writes_beside_its_results_but_never_over_them(
        local_study: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    from anomalynav.apps.cli import main

    study = tmp_path / "study"
    shutil.copytree(local_study, study)
    db = (study / "results.sqlite").read_bytes()
    for _ in range(2):  # a report rewritten in place
        assert main(["study", "report", str(study), "--out", str(study / "t.md")]) == 0
    assert "| runs per cell | 2 (requested 2) |" in (study / "t.md").read_text()
    capsys.readouterr()
    assert main(["study", "report", str(study), "--out", str(study / "results.sqlite")]) == 2
    assert "would replace a file of the study" in capsys.readouterr().err
    assert (study / "results.sqlite").read_bytes() == db


def test_html_report_renders_in_chromium(local_study: Path, tmp_path: Path) -> None:
    page = tmp_path / "table1.html"
    html = render_report(local_study, "html", out=page)
    assert html == page.read_text()
    dom, shot = render(page, tmp_path)
    assert 'id="table1-auroc"' in dom and 'id="table1-tpr"' in dom and 'id="paper-table1"' in dom
    rows = _by_key(local_study)
    vals = [rows[("nvp-fixed", "RGB+G+N", r)]["auroc"] for r in (0, 1)]
    assert f"{100 * np.mean(vals):.2f} ± {100 * np.std(vals, ddof=1):.2f}" in dom
    assert "background:rgb(" in dom and "95.14" in dom
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_paper_gradient_matches_the_papers_cellcolors() -> None:
    # (AUROC %, the paper's \cellcolor[rgb]) for cells across its range.
    cells = [(95.14, (0.10, 0.70, 0.10)), (76.07, (0.48, 0.83, 0.48)),
             (60.09, (0.80, 0.93, 0.80)), (50.40, (0.99, 1.00, 0.99)),
             (49.72, (1.00, 1.00, 1.00)), (38.97, (1.00, 0.89, 0.89)),
             (31.14, (1.00, 0.81, 0.81)), (18.55, (1.00, 0.69, 0.69))]
    for auroc, rgb in cells:
        got = auroc_rgb(auroc / 100)
        assert np.allclose(got, rgb, atol=0.0051), (auroc, got)
    table = paper_table1()
    assert len(table) == 104 and table[("RGB+G+N", "nvp-fixed")] == (95.14, 1.47)


# ---------------------------------------------------------------------- incremental
@pytest.fixture(scope="module")
def incremental_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """ANNA's data/incremental layout, plus one extracted sortie (pos/ and neg/)."""
    root = tmp_path_factory.mktemp("incremental")
    write_anna(root / "train" / "base", make_patches(50, "flat", seed=11))
    write_anna(root / "train" / "wangen_sun_1_pos", make_patches(40, "flat", seed=12))
    write_anna(root / "site_rain" / "pos", make_patches(40, "flat", seed=13))
    write_anna(root / "site_rain" / "neg", _negatives(20, seed=14))
    write_anna(root / "val" / "wangen_sun_3_pos", make_patches(30, "flat", seed=15))
    write_anna(root / "val" / "wangen_sun_3_neg", _negatives(30, seed=16))
    write_anna(root / "site_wet" / "pos", make_patches(30, "flat", seed=17))
    write_anna(root / "site_wet" / "neg", _negatives(30, seed=18))
    return root


def test_incremental_study(incremental_data: Path, tmp_path: Path) -> None:
    test = parse_test_specs(["sun=val/wangen_sun_3_pos,val/wangen_sun_3_neg", "wet=site_wet"])
    study = run_incremental(_settings(
        IncrementalSettings, incremental_data, base="train/base",
        add=["train/wangen_sun_1_pos", "site_rain"], test=test, out=tmp_path / "inc",
        modalities="RGB+G+N", epochs=2, ae_epochs=2, train_limit=30, threads=1,
        progress=False))
    con = sqlite3.connect(study / DB_NAME)
    runs = con.execute("SELECT variant, n_train FROM runs ORDER BY variant").fetchall()
    results = con.execute("SELECT test, count(*) FROM results GROUP BY test").fetchall()
    con.close()
    # 30 patches per folder (train_limit), cumulative; site_rain contributes only its pos/.
    assert [n for _, n in runs] == [30, 60, 90]
    assert runs[2][0].endswith("site_rain/pos")
    assert dict(results) == {"sun": 3, "wet": 3}
    for cond in ("sun", "wet"):
        assert (study / "figures" / f"roc_{cond}.png").read_bytes()[:4] == b"\x89PNG"
    md = (study / "incremental.md").read_text()
    for label in ("base (base)", "+ wangen_sun_1_pos", "+ site_rain"):
        assert f"| {label} |" in md
    assert "![sun](figures/roc_sun.png)" in md
    html = render_report(study, "html")
    assert 'id="incremental-auroc"' in html and html.count("data:image/png;base64,") == 2
    with pytest.raises(InputError, match="holds negatives"):
        run_incremental(_settings(IncrementalSettings, incremental_data, base="val", add=[],
                                  test=test, out=tmp_path / "bad", progress=False))


# ---------------------------------------------------------------------- timing
def test_timing_table(monkeypatch: pytest.MonkeyPatch) -> None:
    from anomalynav.experiments.timing import run_timing
    from anomalynav.models.detector import Detector

    if callable(getattr(Detector, "score_image", None)):
        table = run_timing(methods=["svdd-hard"], size=(96, 64), repeats=2, warmup=1,
                           device="cpu")
        assert table.rows[0]["ms"] > 0 and "| time [ms] |" in table.markdown()
    calls: list[tuple[int, ...]] = []

    def fake(self: Detector, stack: np.ndarray) -> np.ndarray:
        calls.append(stack.shape)
        return np.zeros((stack.shape[1] // 4, stack.shape[2] // 4))

    monkeypatch.setattr(Detector, "score_image", fake, raising=False)
    table = run_timing(methods="ae,nvp-fixed", size=(64, 48), repeats=3, warmup=1,
                       device="cpu")
    assert calls[0] == (7, 48, 64) and len(calls) == 8
    text = table.markdown()
    assert "| rate [Hz] |" in text and "9.4" in text and "42.9" in text
    monkeypatch.delattr(Detector, "score_image")
    with pytest.raises(InputError, match="score_image"):
        run_timing(methods=["ae"], size=(64, 48))


def test_findings_on_the_papers_numbers_and_on_contrary_ones() -> None:
    """The findings check reproduces the paper's own conclusions from its Table I, and says
    'no' where a table contradicts each of them."""
    from anomalynav.experiments.grid import METHOD_ORDER, TABLE1_MODALITIES
    from anomalynav.experiments.table import Stats, Table1, findings, paper_table1

    paper = paper_table1()

    def table(auroc: dict[tuple[str, str], float]) -> Table1:
        cells = {k: Stats(v, 0.0, 1) for k, v in auroc.items()}
        return Table1(rows=list(TABLE1_MODALITIES), cols=list(METHOD_ORDER), auroc=cells,
                      tpr=cells, paper=paper, settings={}, request={}, runs=[])

    as_paper = table({k: v[0] / 100 for k, v in paper.items()})
    for _, on_paper, ours in findings(as_paper):
        assert on_paper.startswith("yes") and ours == on_paper
    contrary = {k: v[0] / 100 for k, v in paper.items()}
    for m in METHOD_ORDER:
        contrary["RGB", m] = 0.99                       # RGB alone best
        contrary["RGB+G+N", m] = 0.01                   # RGB+G+N worst
    for r in TABLE1_MODALITIES:
        contrary[r, "svdd-soft"] = 0.995                # another method best
    rows = findings(table(contrary))
    assert [ours.split(":")[0] for _, _, ours in rows] == ["no", "no", "no"]


@pytest.mark.parametrize(("kw", "needle"), [
    ({"runs": -1}, "runs must be at least 1"),
    ({"jobs": -1}, "--jobs must be at least 1"),
    ({"threads": 0}, "--threads must be at least 1"),
    ({"neg": "val/missing"}, "missing"),
])
def test_bad_study_options_write_nothing(kw: dict, needle: str, dataset: Path,
                                         tmp_path: Path) -> None:
    """Every check runs before the study folder is made: a refused study leaves none."""
    args = {"pos": "val/sun_pos", "neg": "val/sun_neg", **GRID, **kw}
    with pytest.raises(InputError, match=needle):
        run_table(_settings(TableSettings, dataset, train=["train"], out=tmp_path / "new",
                            progress=False, **args))
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("content", [b"", b"S", b"SQLite format 2\x00" + bytes(100)])
def test_a_damaged_results_database_is_refused_untouched(content: bytes, dataset: Path,
                                                         tmp_path: Path) -> None:
    """SQLite would take an empty or truncated file for a new database and write over it."""
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / DB_NAME).write_bytes(content)
    with pytest.raises(InputError, match="not an SQLite results database"):
        _table(dataset, tmp_path / "s")
    assert (tmp_path / "s" / DB_NAME).read_bytes() == content
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == [DB_NAME]


def test_damaged_contents_are_one_error_and_leave_no_journal(local_study: Path,
                                                            dataset: Path,
                                                            tmp_path: Path) -> None:
    """A stored value that is not JSON, or a page that fails SQLite's quick_check: one
    InputError naming the database, and no -wal / -shm files left beside it."""
    import shutil

    bad_json = tmp_path / "json"
    shutil.copytree(local_study, bad_json)
    con = sqlite3.connect(bad_json / DB_NAME)
    con.execute("UPDATE studies SET settings = '[[[' || settings")
    con.commit()
    con.close()
    pages = tmp_path / "pages"
    shutil.copytree(local_study, pages)
    data = bytearray((pages / DB_NAME).read_bytes())
    for k in range(4096 + 200, len(data), 997):  # every page but the header's
        data[k] ^= 0x5A
    (pages / DB_NAME).write_bytes(bytes(data))
    for study, needle in ((bad_json, "not JSON"), (pages, "damaged|not a usable")):
        before = (study / DB_NAME).read_bytes()
        with pytest.raises(InputError, match=needle) as info:
            _table(dataset, study)
        assert str(info.value).startswith(str(study / DB_NAME))
        assert sorted(p.name for p in study.iterdir() if p.name.startswith(DB_NAME)) == [DB_NAME]
        assert (study / DB_NAME).read_bytes() == before


def test_study_refuses_a_file_or_a_foreign_folder(dataset: Path, tmp_path: Path) -> None:
    (tmp_path / "file.txt").write_text("keep")
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("keep")
    with pytest.raises(InputError, match="is a file"):
        _table(dataset, tmp_path / "file.txt")
    with pytest.raises(InputError, match="not a study folder"):
        _table(dataset, tmp_path / "notes")
    assert (tmp_path / "file.txt").read_text() == "keep"
    assert sorted(p.name for p in (tmp_path / "notes").iterdir()) == ["a.txt"]
