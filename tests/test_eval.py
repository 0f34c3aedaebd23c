"""evaluation + `mvdepth eval`: matching, file kinds, resizing, reports, error maps, one-line errors."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import assert_one_line_error
from mvdepth_cli import depth_io
from mvdepth_cli.cli import cli
from mvdepth_cli.errors import MvdepthError, MvdepthWarning
from mvdepth_cli.evaluation import evaluate_paths, match_files
from mvdepth_cli.metrics import SUMMARY_KEYS


def _run(*args: str | Path):
    return CliRunner().invoke(cli, ["eval", *map(str, args)])


def _gt_png(path: Path, depth_m: np.ndarray, scale: float = 1000.0) -> Path:
    depth_io.write_depth_png(path, depth_m, scale)
    return path


def _inv_exr(path: Path, depth_m: np.ndarray) -> Path:
    depth_io.write_exr(path, (1.0 / np.asarray(depth_m)).astype(np.float32))
    return path


def test_two_files_metrics_json_csv(tmp_path: Path) -> None:
    gt = _gt_png(tmp_path / "g.png", np.full((4, 6), 2.0))
    pred = _inv_exr(tmp_path / "s.invdepth.exr", np.full((4, 6), 2.4))
    result = _run(pred, gt, "--gt-scale", 1000, "--json", tmp_path / "m.json", "--csv", tmp_path / "m.csv")
    assert result.exit_code == 0, result.output
    assert "L1-rel" in result.output and "C.P.%" in result.output
    summary = json.loads((tmp_path / "m.json").read_text())
    assert set(summary) == set(SUMMARY_KEYS)
    assert summary["l1_rel"] == pytest.approx(0.2) and summary["l1_inv"] == pytest.approx(1 / 2 - 1 / 2.4)
    assert summary["cp"] == 0.0 and summary["delta1"] == 1.0 and summary["density"] == 1.0
    assert summary["n_frames"] == 1 and summary["n_pixels"] == 24
    rows = list(csv.DictReader((tmp_path / "m.csv").open()))
    assert len(rows) == 1 and rows[0]["frame"] == "s"
    assert float(rows[0]["sq_rel"]) == pytest.approx(0.4**2 / 2) and rows[0]["n_pixels"] == "24"


def test_gt_scale_is_applied(tmp_path: Path) -> None:
    gt = _gt_png(tmp_path / "g.png", np.full((2, 2), 2.0), scale=5000.0)
    pred = _inv_exr(tmp_path / "s.invdepth.exr", np.full((2, 2), 2.0))
    assert evaluate_paths(pred, gt, gt_scale=5000.0).summary["l1_rel"] == pytest.approx(0.0)
    with pytest.warns(MvdepthWarning, match="--gt-scale 5000 would fit"):  # prediction / g = 0.2
        assert evaluate_paths(pred, gt, gt_scale=1000.0).summary["l1_rel"] == pytest.approx(0.8)  # g = 10 m


def test_folder_matching_lists_unmatched(tmp_path: Path) -> None:
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    pred.mkdir(), gt.mkdir()
    ones = np.ones((3, 3))
    _inv_exr(pred / "a.invdepth.exr", ones)
    depth_io.write_depth_png(pred / "a.depth.png", 3 * ones)  # same frame: the EXR is preferred
    depth_io.write_preview_png(pred / "a.preview.png", ones)
    _inv_exr(pred / "b.invdepth.exr", ones)
    _inv_exr(pred / "c.invdepth.exr", ones)
    _gt_png(gt / "a.png", ones)
    _gt_png(gt / "b.depth.png", ones)
    _gt_png(gt / "d.png", ones)
    (gt / "notes.txt").write_text("ignored")
    m = match_files(pred, gt)
    assert [(k, p.name, g.name) for k, p, g in m.pairs] == [
        ("a", "a.invdepth.exr", "a.png"), ("b", "b.invdepth.exr", "b.depth.png")]
    assert [p.name for p in m.unmatched_pred] == ["c.invdepth.exr"]
    assert [p.name for p in m.unmatched_gt] == ["d.png"]
    result = _run(pred, gt, "--gt-scale", 1000, "--json", tmp_path / "s.json")
    assert result.exit_code == 0, result.output
    assert "unmatched predictions (1): c.invdepth.exr" in result.output
    assert "unmatched ground-truth files (1): d.png" in result.output
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["n_frames"] == 2 and summary["l1_rel"] == pytest.approx(0.0)


def test_confidence_maps_are_neither_predictions_nor_ground_truth(tmp_path: Path) -> None:
    from mvdepth_cli.confidence import write_confidence_png

    pred, gt = tmp_path / "pred", tmp_path / "gt"
    pred.mkdir(), gt.mkdir()
    ones = np.ones((3, 3))
    depth_io.write_depth_png(pred / "a.depth.png", 3 * ones)
    write_confidence_png(pred / "a.confidence.png", ones)  # as predict writes beside it
    _gt_png(gt / "a.png", ones)
    write_confidence_png(gt / "a.confidence.png", ones)  # an output folder taken as ground truth
    m = match_files(pred, gt, "depth")
    assert [(k, p.name, g.name) for k, p, g in m.pairs] == [("a", "a.depth.png", "a.png")]
    assert m.unmatched_pred == [] and m.unmatched_gt == []


def test_seven_scenes_names_match(tmp_path: Path) -> None:
    pred, gt = tmp_path / "pred", tmp_path / "seq"
    pred.mkdir(), gt.mkdir()
    _inv_exr(pred / "frame-000000.color.invdepth.exr", np.full((2, 2), 1.0))
    _gt_png(gt / "frame-000000.depth.png", np.full((2, 2), 2.0))
    depth_io.write_png_rgb(gt / "frame-000000.color.png", np.zeros((2, 2, 3), np.uint8))  # not depth
    (gt / "frame-000000.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    m = match_files(pred, gt)
    assert [(k, g.name) for k, _, g in m.pairs] == [("frame-000000", "frame-000000.depth.png")]
    assert m.unmatched_gt == [] and m.unmatched_pred == []


@pytest.mark.parametrize("gt_name", ["g.png", "g.exr", "g.npy"])
@pytest.mark.parametrize("pred_name, kind", [
    ("s.invdepth.exr", "auto"), ("s.depth.exr", "auto"), ("s.depth.png", "auto"),
    ("s.invdepth.npy", "auto"), ("s.npy", "depth"), ("s.exr", "invdepth"),
])
def test_each_file_kind(tmp_path: Path, gt_name: str, pred_name: str, kind: str) -> None:
    gt_depth = np.array([[1.0, 2.0], [4.0, 0.0]])  # the 0 is invalid ground truth
    pred_depth = np.array([[1.0, 2.5], [4.0, 3.0]])
    gt = tmp_path / gt_name
    {"g.png": lambda: _gt_png(gt, gt_depth, 5000.0), "g.exr": lambda: depth_io.write_exr(gt, gt_depth),
     "g.npy": lambda: np.save(gt, gt_depth)}[gt_name]()
    pred = tmp_path / pred_name
    if "invdepth" in pred_name or kind == "invdepth":
        inv = (1.0 / pred_depth).astype(np.float32)
        depth_io.write_exr(pred, inv) if pred.suffix == ".exr" else np.save(pred, inv)
    elif pred.suffix == ".png":
        depth_io.write_depth_png(pred, pred_depth, 5000.0)
    elif pred.suffix == ".exr":
        depth_io.write_exr(pred, pred_depth)
    else:
        np.save(pred, pred_depth)
    s = evaluate_paths(pred, gt, pred_kind=kind).summary
    assert s["n_pixels"] == 3
    assert s["l1_rel"] == pytest.approx(0.25 / 3, rel=1e-6)  # only 2.5 vs 2 is off, by 25 %
    assert s["cp"] == pytest.approx(200 / 3)


def test_prediction_resized_to_gt_or_reverse(tmp_path: Path) -> None:
    gt_depth = np.full((8, 12), 2.0)
    gt_depth[:, 6:] = 4.0
    gt = _gt_png(tmp_path / "g.png", gt_depth)
    pred_depth = np.full((4, 6), 2.0)
    pred_depth[:, 3:] = 4.0
    pred = _inv_exr(tmp_path / "s.invdepth.exr", pred_depth)
    r = evaluate_paths(pred, gt, gt_scale=1000.0)
    assert r.frames[0].shape == (8, 12) and r.summary["n_pixels"] == 96 and r.summary["l1_rel"] == 0.0
    r = evaluate_paths(pred, gt, gt_scale=1000.0, resize="gt-to-pred")
    assert r.frames[0].shape == (4, 6) and r.summary["n_pixels"] == 24 and r.summary["l1_rel"] == 0.0


def test_aspect_mismatch_one_line_error(tmp_path: Path) -> None:
    gt = _gt_png(tmp_path / "g.png", np.full((480, 640), 2.0))
    pred = _inv_exr(tmp_path / "s.invdepth.exr", np.full((256, 320), 2.0))
    assert_one_line_error(_run(pred, gt, "--gt-scale", 1000), str(pred), "aspect ratio", "320x256", alone=True)
    result = _run(pred, gt, "--gt-scale", 1000, "--any-aspect", "--resize", "gt-to-pred")
    assert result.exit_code == 0, result.output


def test_empty_folder_one_line_error(tmp_path: Path) -> None:
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    pred.mkdir(), gt.mkdir()
    _gt_png(gt / "a.png", np.ones((2, 2)))
    assert_one_line_error(_run(pred, gt), str(pred), "no prediction files", alone=True)
    _inv_exr(pred / "a.invdepth.exr", np.ones((2, 2)))
    (gt / "a.png").unlink()
    assert_one_line_error(_run(pred, gt), str(gt), "no ground-truth", alone=True)


def test_no_match_and_missing_and_file_vs_folder(tmp_path: Path) -> None:
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    pred.mkdir(), gt.mkdir()
    _inv_exr(pred / "a.invdepth.exr", np.ones((2, 2)))
    _gt_png(gt / "b.png", np.ones((2, 2)))
    assert_one_line_error(_run(pred, gt), "no prediction matches", alone=True)
    assert_one_line_error(_run(tmp_path / "nope", gt), "nope", "no such file", alone=True)
    assert_one_line_error(_run(pred / "a.invdepth.exr", gt), "two files or two folders", alone=True)


@pytest.mark.parametrize("bad_name, content", [
    ("b.invdepth.exr", b"not an exr at all"), ("b.invdepth.exr", b""), ("b.depth.png", b"\x89PNG\r\n\x1a\n"),
])
def test_unreadable_file_one_line_error(tmp_path: Path, bad_name: str, content: bytes) -> None:
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    pred.mkdir(), gt.mkdir()
    for key in ("a", "b"):
        _gt_png(gt / f"{key}.png", np.ones((2, 2)))
    _inv_exr(pred / "a.invdepth.exr", np.ones((2, 2)))
    (pred / bad_name).write_bytes(content)
    assert_one_line_error(_run(pred, gt), str(pred / bad_name), alone=True)


def test_gt_depth_png_of_wrong_bit_depth(tmp_path: Path) -> None:
    gt = tmp_path / "g.png"
    depth_io.write_png_rgb(gt, np.full((2, 2, 3), 9, np.uint8))
    pred = _inv_exr(tmp_path / "s.invdepth.exr", np.ones((2, 2)))
    assert_one_line_error(_run(pred, gt), str(gt), "16-bit", alone=True)


def test_plain_exr_needs_kind_and_unwritable_json(tmp_path: Path) -> None:
    gt = _gt_png(tmp_path / "g.png", np.ones((2, 2)))
    pred = _inv_exr(tmp_path / "plain.exr", np.ones((2, 2)))
    assert_one_line_error(_run(pred, gt), "cannot tell depth from inverse depth", alone=True)
    assert _run(pred, gt, "--pred-kind", "invdepth", "--gt-scale", 1000).exit_code == 0
    out = tmp_path / "missing" / "m.json"
    assert_one_line_error(_run(pred, gt, "--pred-kind", "invdepth", "--json", out), str(out), "cannot write", alone=True)


def test_no_scorable_pixel_in_any_frame_is_an_error(tmp_path: Path) -> None:
    # every prediction invalid: once null metrics and exit 0; now one line, a non-zero exit, no JSON
    gt = _gt_png(tmp_path / "g.png", np.ones((2, 2)))
    pred = tmp_path / "s.invdepth.exr"
    depth_io.write_exr(pred, np.zeros((2, 2)))
    result = _run(pred, gt, "--gt-scale", 1000, "--json", tmp_path / "m.json", "--error-maps", tmp_path / "maps")
    assert result.exit_code != 0 and "no prediction is valid where the ground truth is" in result.output
    assert len(result.output.strip().splitlines()) == 1 and "Traceback" not in result.output
    assert not (tmp_path / "m.json").exists() and not (tmp_path / "maps").exists()
    # ground truth out of range for the scale given (millimetres read as 1/5000 m)
    depth_io.write_exr(pred, np.full((2, 2), 0.5))
    result = _run(pred, gt, "--gt-scale", 5e6)
    assert result.exit_code != 0 and "check --gt-scale" in result.output


def test_error_maps_written(tmp_path: Path) -> None:
    gt_depth = np.linspace(1.0, 4.0, 8 * 10).reshape(8, 10)
    gt = _gt_png(tmp_path / "g.png", gt_depth)
    pred_depth = gt_depth.copy()
    pred_depth[:4] *= 1.5
    pred = _inv_exr(tmp_path / "f1.invdepth.exr", pred_depth)
    result = _run(pred, gt, "--gt-scale", 1000, "--error-maps", tmp_path / "maps")
    assert result.exit_code == 0, result.output
    figure = depth_io.read_rgb(tmp_path / "maps" / "f1.error.png")
    zoom = 24  # panels of 10 px are enlarged to 240 px
    assert figure.shape[1] == 3 * 10 * zoom + 2 * 6 and figure.shape[0] > 8 * zoom
    error_panel = figure[24:24 + 8 * zoom, 2 * (10 * zoom + 6):]
    # the bottom half has no error -> the colour map's low end; the top half does not
    assert not np.array_equal(error_panel[0, 0], error_panel[-1, 0])
    with pytest.raises(MvdepthError, match="16-bit"):
        evaluate_paths(tmp_path / "maps" / "f1.error.png", gt, pred_kind="depth")


# --- the ground truth's scale looks wrong (#17) --------------------------------------------------------------

def _room(tmp_path: Path, gt_codes_per_m: float, gt_ext: str = ".png") -> tuple[Path, Path]:
    """A prediction within 10 % of a 1-4 m ground truth, the ground truth written at `gt_codes_per_m`
    (PNG) or in millimetres (EXR)."""
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 4.0, (24, 32))
    pred = _inv_exr(tmp_path / "s.invdepth.exr", depth * rng.uniform(0.9, 1.1, depth.shape))
    if gt_ext == ".png":
        return pred, _gt_png(tmp_path / "s.png", depth, scale=gt_codes_per_m)
    depth_io.write_exr(tmp_path / "s.exr", (depth * 1000.0).astype(np.float32))
    return pred, tmp_path / "s.exr"


@pytest.mark.parametrize("written,read,fix", [(1000.0, 5000.0, "1000"), (5000.0, 1000.0, "5000")])
def test_eval_warns_when_the_ground_truth_scale_looks_wrong(tmp_path: Path, written: float, read: float,
                                                            fix: str) -> None:
    pred, gt = _room(tmp_path, written)
    result = _run(pred, gt, "--gt-scale", read)
    assert result.exit_code == 0, result.output
    warning = [line for line in result.output.splitlines() if line.startswith("Warning: ")]
    assert len(warning) == 1 and f"--gt-scale {fix} would fit" in warning[0], result.output
    assert str(gt) in warning[0] and "median ratio" in warning[0]
    right = _run(pred, gt, "--gt-scale", written)
    assert right.exit_code == 0 and "Warning" not in right.output, right.output


def test_eval_scale_hint_where_nothing_could_be_scored(tmp_path: Path) -> None:
    pred, gt = _room(tmp_path, 1000.0)  # millimetre PNG read as 1 code per metre: 1000-4000 m, none scored
    assert_one_line_error(_run(pred, gt, "--gt-scale", 1), "no pixel could be scored", "--gt-scale 1000 would fit", alone=True)
    (tmp_path / "exr").mkdir()
    pred, gt = _room(tmp_path / "exr", 1000.0, ".exr")  # EXR in millimetres
    assert_one_line_error(_run(pred, gt), "--gt-scale applies to PNG", "divide it by 1000", alone=True)


def test_eval_no_scale_warning_off_the_factors() -> None:
    from mvdepth_cli.sanity import check_gt_scale

    assert check_gt_scale(1.0, 5000.0, "g") is None and check_gt_scale(2.0, 5000.0, "g") is None
    assert check_gt_scale(float("nan"), 5000.0, "g") is None
    assert "--gt-scale 1000 would fit" in check_gt_scale(4.4, 5000.0, "g")
    assert "--gt-scale 1000 would fit" in check_gt_scale(0.0012, 1.0, "g")
