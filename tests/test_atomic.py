"""The one atomic-write primitive: staged files, their commit and discard, and the writers built on it."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from mvdepth_cli.atomic import FILE_MODE, StagedFile, atomic_file, stale_temps
from mvdepth_cli.errors import MvdepthError


def test_a_staged_file_appears_whole_on_commit_and_not_at_all_on_discard(tmp_path: Path) -> None:
    target = tmp_path / "rows.csv"
    staged = StagedFile(target, text=True)
    staged.write("a,b\n")
    assert not target.exists() and [p.name for p in stale_temps(tmp_path, ["rows.csv"])] == [staged.tmp.name]
    staged.commit()
    assert target.read_text() == "a,b\n" and os.listdir(tmp_path) == ["rows.csv"]
    assert os.stat(target).st_mode & 0o777 == FILE_MODE
    again = StagedFile(target)
    again.write(b"other")
    again.discard()
    assert target.read_text() == "a,b\n" and os.listdir(tmp_path) == ["rows.csv"]


def test_an_error_in_the_block_names_the_output_and_leaves_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(MvdepthError, match=f"{target}: cannot write: encoder broke"):
        with atomic_file(target) as staged:
            staged.write(b"partial")
            raise RuntimeError("encoder broke")
    assert target.read_bytes() == b"old" and os.listdir(tmp_path) == ["out.bin"]
    with pytest.raises(KeyboardInterrupt):  # interrupts pass through as they are
        with atomic_file(target) as staged:
            raise KeyboardInterrupt
    assert os.listdir(tmp_path) == ["out.bin"]


def test_checkpoints_are_written_through_it(tmp_path: Path) -> None:
    from mvdepth_cli.checkpoint import ModelSettings, load_model, save_model
    from mvdepth_cli.model import MVDepthNet

    settings = ModelSettings(width=0.25)
    path = save_model(tmp_path / "m.safetensors", MVDepthNet(width=0.25), settings)
    assert os.listdir(tmp_path) == ["m.safetensors"] and os.stat(path).st_mode & 0o777 == FILE_MODE
    assert load_model(path)[1].width == 0.25
