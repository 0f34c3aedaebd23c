"""`sequence --rerun FILE.rrd` (read back: one entry per processed frame on each entity, at the
frames' places, with their poses) and `sequence --mesh` (the same mesh as `mvdepth fuse` of the
folder); without rerun-sdk, one line naming the extra."""
from __future__ import annotations

import sys

import numpy as np
import pytest
from click.testing import CliRunner

from mvdepth_cli.cameras_io import read_cameras
from mvdepth_cli.cli import cli
from mvdepth_cli.depth_io.mesh import read_mesh_ply

from conftest import assert_one_line_error
from test_sequence import hand_path, write_dvmvs


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return write_dvmvs(tmp_path_factory.mktemp("live") / "scene", hand_path()[:8])


def invoke(*args: object):
    return CliRunner().invoke(cli, [str(a) for a in args])


def test_rerun_recording_holds_one_entry_per_frame(folder, tmp_path):
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    from mvdepth_cli.live_view import ENTITIES, read_rrd_counts

    out, rrd = tmp_path / "out", tmp_path / "run.rrd"
    result = invoke("sequence", folder, "--out", out, "--method", "sgm", "--quiet", "--rerun", rrd)
    assert result.exit_code == 0, result.output
    cameras = read_cameras(out)
    assert len(cameras) == 6  # the first two frames (one pose) have no measurement frame
    assert read_rrd_counts(rrd) == dict.fromkeys(ENTITIES, len(cameras))
    frames, translations = [], []
    for chunk in RrdReader(str(rrd)).stream():  # the camera's rows, in one chunk or several
        if str(chunk.entity_path).lstrip("/") == "world/camera" and not chunk.is_static:
            batch = chunk.to_record_batch()
            frames += batch.column("frame").to_pylist()
            translations += [row[0] for row in batch.column("Transform3D:translation").to_pylist()]
    order = np.argsort(frames)
    frames, translations = [frames[k] for k in order], np.array(translations)[order]
    assert frames == [int(c.stem) for c in cameras] == [2, 3, 4, 5, 6, 7]
    np.testing.assert_allclose(translations, [c.world_T_cam[:3, 3] for c in cameras], atol=1e-6)
    again = invoke("sequence", folder, "--out", out, "--method", "sgm", "--quiet", "--rerun", rrd)
    assert again.exit_code == 0 and "6 already done" in again.output
    assert read_rrd_counts(rrd) == dict.fromkeys(ENTITIES, 6)  # resumed frames are logged too
    assert not list(tmp_path.glob(".run.rrd*"))


def test_rerun_without_the_sdk_names_the_extra(folder, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)
    result = invoke("sequence", folder, "--out", tmp_path / "out", "--method", "sgm", "--rerun", tmp_path / "r.rrd")
    assert_one_line_error(result, "--rerun needs rerun-sdk", ".[rerun]")
    assert not (tmp_path / "out").exists() and not (tmp_path / "r.rrd").exists()


@pytest.mark.slow
def test_sequence_mesh_equals_fuse_of_the_folder(folder, tmp_path):
    out = tmp_path / "out"
    result = invoke("sequence", folder, "--out", out, "--method", "sgm", "--quiet", "--mesh", tmp_path / "a.ply",
                    "--voxel", "0.1")
    assert result.exit_code == 0, result.output
    assert "mesh:" in result.output
    fused = invoke("fuse", out, "--voxel", "0.1", "--images", folder / "images", "--mesh", tmp_path / "b.ply")
    assert fused.exit_code == 0, fused.output
    for a, b in zip(read_mesh_ply(tmp_path / "a.ply"), read_mesh_ply(tmp_path / "b.ply")):
        np.testing.assert_array_equal(a, b)
    assert len(read_mesh_ply(tmp_path / "a.ply")[1]) > 50


def test_mesh_and_rerun_take_one_folder(folder, tmp_path):
    result = invoke("sequence", folder, folder, "--out", tmp_path / "out", "--mesh", tmp_path / "m.ply")
    assert_one_line_error(result, "--mesh and --rerun take one sequence FOLDER")
    assert not (tmp_path / "m.ply").exists()
