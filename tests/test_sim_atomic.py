"""Atomic writes: the old file/folder survives a failure; nothing half-written is left."""
from __future__ import annotations

import os
import stat

import pytest

from sim.base.atomic import replace_folder, write_atomic


def test_write_atomic_text_and_bytes_readable_by_others(tmp_path):
    old = os.umask(0o022)
    try:
        write_atomic(tmp_path / "a" / "x.txt", "one\ntwo\n")
        write_atomic(tmp_path / "a" / "y.bin", b"\x00\x01")
    finally:
        os.umask(old)
    assert (tmp_path / "a" / "x.txt").read_bytes() == b"one\ntwo\n"
    assert (tmp_path / "a" / "y.bin").read_bytes() == b"\x00\x01"
    assert stat.S_IMODE((tmp_path / "a" / "x.txt").stat().st_mode) == 0o644
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["x.txt", "y.bin"]


def test_replace_folder_failure_keeps_the_old_folder(tmp_path):
    folder = tmp_path / "data"
    replace_folder(folder, lambda d: (d / "f.csv").write_text("old"))

    def failing(staging):
        (staging / "f.csv").write_text("new, half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        replace_folder(folder, failing)
    assert (folder / "f.csv").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["data"]  # no staging or .old folders left

    replace_folder(folder, lambda d: (d / "g.csv").write_text("new"))
    assert [p.name for p in folder.iterdir()] == ["g.csv"]
    assert [p.name for p in tmp_path.iterdir()] == ["data"]
