"""Atomic outputs: temporaries of killed runs are removed, live ones and other files are not."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from anomalynav.atomic import atomic_dir, atomic_file, remove_stale
from anomalynav.errors import InputError


def _dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    return int(proc.stdout)


def test_remove_stale_takes_only_temporaries_of_dead_processes(tmp_path: Path) -> None:
    dead = _dead_pid()
    out = tmp_path / "run"
    stale_dir = tmp_path / f".run.{dead}.abc123de.tmp"
    (stale_dir / "logs").mkdir(parents=True)
    stale_file = tmp_path / f".run.{dead}.x1abcdef.tmp.json"
    stale_file.write_text("{}")
    stale_old = tmp_path / f".run.old-{dead}"
    stale_old.mkdir()
    keep = [tmp_path / f".run.{os.getpid()}.mineabcd.tmp",   # this process: in use
            tmp_path / ".run.1.initinit.tmp",                   # pid 1 is alive
            tmp_path / f".runs.{dead}.otherabc.tmp",           # another output's
            tmp_path / f".run.{dead}.notes",                # not a temporary name
            tmp_path / f".r.424242.{dead}.abcd1234.tmp",     # output "r.424242"'s
            tmp_path / "run"]
    for path in keep:
        path.mkdir()
    assert remove_stale(tmp_path / "r") == []  # "r" has no temporaries: r.424242's aren't
    removed = remove_stale(out)
    assert sorted(removed) == sorted([stale_dir, stale_file, stale_old])
    assert all(p.exists() for p in keep)
    assert not stale_dir.exists() and not stale_file.exists() and not stale_old.exists()


def test_atomic_outputs_clear_stale_temporaries_and_leave_none(tmp_path: Path) -> None:
    dead = _dead_pid()
    (tmp_path / f".out.{dead}.zzzzzzzz.tmp").mkdir()
    (tmp_path / f".m.json.{dead}.zzzzzzzz.tmp.json").write_text("")
    with atomic_dir(tmp_path / "out") as tmp:
        (tmp / "a.txt").write_text("a")
    with atomic_file(tmp_path / "m.json") as tmp:
        tmp.write_text("{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "out"]


def test_atomic_file_refuses_a_folder_and_dot_outputs_resolve(tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch
                                                              ) -> None:
    (tmp_path / "d").mkdir()
    with pytest.raises(InputError, match="is a folder"), atomic_file(tmp_path / "d"):
        pass
    monkeypatch.chdir(tmp_path / "d")
    with atomic_dir(".") as tmp:
        (tmp / "x").write_text("x")
    assert (tmp_path / "d" / "x").read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


def test_an_output_killed_between_its_renames_comes_back(tmp_path: Path) -> None:
    """SIGKILL after the old output was moved aside, before the new one took its place:
    the next run restores the old output instead of deleting it."""
    old = tmp_path / f".run.old-{_dead_pid()}"
    old.mkdir()
    (old / "model.json").write_text("{}")
    assert remove_stale(tmp_path / "run") == []
    assert (tmp_path / "run" / "model.json").read_text() == "{}" and not old.exists()


def test_an_output_through_a_symbolic_link_replaces_what_it_points_to(tmp_path: Path) -> None:
    """The link keeps leading to the newest output and no temporary stays behind; a loop of
    links is one InputError, not Python's RuntimeError."""
    real = tmp_path / "real"
    with atomic_dir(real) as tmp:
        (tmp / "a.txt").write_text("first")
    (tmp_path / "link").symlink_to("real")
    with atomic_dir(tmp_path / "link") as tmp:
        (tmp / "a.txt").write_text("second")
    (tmp_path / "f.json").write_text("{}")
    (tmp_path / "flink").symlink_to("f.json")
    with atomic_file(tmp_path / "flink") as tmp:
        tmp.write_text('{"new": 1}')
    assert (tmp_path / "link").is_symlink() and (tmp_path / "flink").is_symlink()
    assert (real / "a.txt").read_text() == "second"
    assert (tmp_path / "f.json").read_text() == '{"new": 1}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.json", "flink", "link", "real"]
    (tmp_path / "loop").symlink_to("loop")
    for make in (atomic_dir, atomic_file):
        with pytest.raises(InputError, match="loop of symbolic links"), make(tmp_path / "loop"):
            pass
