"""The pieces of the precision work: depth-edge masks, clean generated scenes (and their share in
training), the Middlebury pair reader with its PFM ground truth, and the protocol's per-view scoring."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from mvdepth_cli.datasets.middlebury import read_pair, read_pairs
from mvdepth_cli.depth_io import read_pfm
from mvdepth_cli.errors import MvdepthError
from mvdepth_cli.metrics import cp_off_edges, depth_edge_mask, mean_metrics
from mvdepth_cli.protocol import View, score_frame
from mvdepth_cli.synthetic import SceneGenerator, SyntheticSample
from mvdepth_cli.training.data import SampleConfig, make_training_tensors
from mvdepth_cli.training.sources import SyntheticSource


def test_edge_mask_marks_pixels_within_the_radius_of_a_jump_only() -> None:
    gt = np.full((20, 30), 2.0, np.float32)
    gt[:, 15:] = 2.2  # inverse depth 0.5 vs 0.4545: a 10 % jump between columns 14 and 15
    near = depth_edge_mask(gt, jump=0.05, radius=3)
    assert near[:, 11:19].all() and not near[:, :11].any() and not near[:, 19:].any()  # edge columns 14, 15 +- 3
    # a 4 % step is not an edge; the border of unknown depth is
    gt2 = np.full((10, 10), 2.0, np.float32)
    gt2[:, 5:] = 2.08
    assert not depth_edge_mask(gt2, jump=0.05, radius=3).any()
    gt2[:3] = 0.0
    near2 = depth_edge_mask(gt2, jump=0.05, radius=1)
    assert near2[1:4].all() and not near2[5:].any()
    assert depth_edge_mask(gt, radius=0).sum() == 2 * 20  # the pair of columns itself


def test_cp_off_edges_scores_only_pixels_away_from_edges() -> None:
    gt = np.full((20, 30), 2.0, np.float32)
    gt[:, 15:] = 3.0
    pred = gt.copy()
    pred[:, 13:17] = 10.0  # wrong only at the edge
    assert cp_off_edges(pred, gt) == 100.0
    rows = [{**{k: 1.0 for k in ("l1_rel", "l1_inv", "sc_inv", "cp", "abs_rel", "sq_rel", "rmse", "rmse_log",
                                 "delta1", "delta2", "delta3", "density")}, "n_pixels": 1, "cp_off_edges": v}
            for v in (50.0, 70.0)]
    assert mean_metrics(rows)["cp_off_edges"] == 60.0


def test_score_frame_resizes_and_adds_the_edge_column() -> None:
    gt = np.full((512, 640), 4.0, np.float32)
    m = score_frame(np.full((128, 160), 0.25, np.float32), gt)
    assert m["cp"] == 100.0 and m["cp_off_edges"] == 100.0 and m["n_pixels"] == 320 * 256


def test_clean_scenes_share_scene_and_cameras_but_not_sensor_effects() -> None:
    noisy = SceneGenerator(height=48, width=64, n_meas=(2, 2)).sample(10_000_123)
    clean = SceneGenerator(height=48, width=64, n_meas=(2, 2), clean=True).sample(10_000_123)
    np.testing.assert_array_equal(noisy.depth_m, clean.depth_m)
    np.testing.assert_array_equal(noisy.world_T_meas[0], clean.world_T_meas[0])
    assert not np.array_equal(noisy.ref_rgb, clean.ref_rgb)
    # no noise: rendering the same seed twice clean is identical, and flat regions have no grain
    again = SceneGenerator(height=48, width=64, n_meas=(2, 2), clean=True).sample(10_000_123)
    np.testing.assert_array_equal(clean.ref_rgb, again.ref_rgb)


def test_light_sensor_lies_between_ordinary_and_clean() -> None:
    """sensor=0.3: the same scene and cameras; its images differ less from the clean ones than the
    ordinary ones do, and sensor=1 is the ordinary rendering exactly."""
    kw = dict(height=48, width=64, n_meas=(2, 2))
    seed = 10_000_124
    noisy, clean = SceneGenerator(**kw).sample(seed), SceneGenerator(**kw, clean=True).sample(seed)
    light = SceneGenerator(**kw, sensor=0.3).sample(seed)
    np.testing.assert_array_equal(light.depth_m, clean.depth_m)
    np.testing.assert_array_equal(SceneGenerator(**kw, sensor=1.0).sample(seed).ref_rgb, noisy.ref_rgb)

    def gap(a: SyntheticSample) -> float:
        return float(np.mean([np.abs(x.astype(float) - y).mean()
                              for x, y in zip([a.ref_rgb, *a.meas_rgbs], [clean.ref_rgb, *clean.meas_rgbs])]))
    assert 0.0 < gap(light) < gap(noisy)
    with pytest.raises(ValueError, match="sensor"):
        SceneGenerator(**kw, sensor=1.5)


def test_clean_share_of_a_synthetic_source_and_no_photometric_augmentation_for_clean_samples() -> None:
    src = SyntheticSource(48, 64, seed_offset=10_000_000, n_meas=(1, 1), clean_share=0.5)
    flags = [src.is_clean(i) for i in range(400)]
    assert 0.4 < np.mean(flags) < 0.6 and flags == [src.is_clean(i) for i in range(400)]
    i = flags.index(True)
    sample = src(i)
    assert sample.clean
    cfg = SampleConfig(width=64, height=48)
    a = make_training_tensors(sample, cfg, np.random.default_rng(0))
    b = make_training_tensors(sample, cfg, np.random.default_rng(0))
    np.testing.assert_array_equal(a["ref"].numpy(), b["ref"].numpy())
    with pytest.raises(ValueError, match="clean_share"):
        SyntheticSource(48, 64, clean_share=1.5)
    assert not any(SyntheticSource(48, 64).is_clean(i) for i in range(50))


def _pfm(path, array, little=True) -> None:
    h, w = array.shape
    raster = np.ascontiguousarray(array[::-1]).astype("<f4" if little else ">f4").tobytes()
    path.write_bytes(f"Pf\n{w} {h}\n{-1.0 if little else 1.0}\n".encode() + raster)


def test_pfm_round_trip_both_byte_orders_and_bad_files(tmp_path) -> None:
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    a[0, 0] = np.inf
    for little in (True, False):
        _pfm(tmp_path / "d.pfm", a, little)
        np.testing.assert_array_equal(read_pfm(tmp_path / "d.pfm"), a)
    (tmp_path / "bad.pfm").write_bytes(b"P5\n4 3\n255\n" + bytes(12))
    with pytest.raises(MvdepthError, match="bad.pfm: not a PFM"):
        read_pfm(tmp_path / "bad.pfm")
    (tmp_path / "cut.pfm").write_bytes(b"Pf\n4 3\n-1.0\n" + bytes(20))
    with pytest.raises(MvdepthError, match="cut.pfm: PFM raster is cut off"):
        read_pfm(tmp_path / "cut.pfm")


def _pair_folder(folder, disp=8.0) -> None:
    import cv2

    folder.mkdir(parents=True)
    img = (np.random.default_rng(0).random((30, 40, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(folder / "im0.png"), img)
    cv2.imwrite(str(folder / "im1.png"), img)
    (folder / "calib.txt").write_text("cam0=[100 0 20; 0 100 15; 0 0 1]\ncam1=[100 0 22; 0 100 15; 0 0 1]\n"
                                      "doffs=2\nbaseline=200\nwidth=40\nheight=30\n")
    d = np.full((30, 40), disp, np.float32)
    d[0, 0] = np.inf
    _pfm(folder / "disp0GT.pfm", d)


def test_middlebury_pair_depth_poses_and_intrinsics(tmp_path) -> None:
    _pair_folder(tmp_path / "Scene")
    pair = read_pair(tmp_path / "Scene")
    # depth = 0.2 m * 100 px / (8 + 2) px = 2 m; unknown disparity -> 0
    assert pair.depth_m[5, 5] == pytest.approx(2.0) and pair.depth_m[0, 0] == 0.0
    assert pair.world_T_meas[0, 3] == pytest.approx(0.2) and pair.K_meas[0, 2] == 22.0
    assert [p.name for p in read_pairs(tmp_path)] == ["Scene"]
    view = View(pair.name, pair.ref_rgb, [pair.meas_rgb], [pair.K_ref, pair.K_meas], pair.world_T_ref,
                [pair.world_T_meas], pair.depth_m)
    assert view.Ks[1][0, 2] == 22.0


def test_middlebury_bad_calibration_names_the_file(tmp_path) -> None:
    _pair_folder(tmp_path / "S")
    (tmp_path / "S" / "calib.txt").write_text("cam0=[100 0 20; 0 100 15]\ncam1=[100 0 22; 0 100 15; 0 0 1]\n"
                                              "doffs=2\nbaseline=200\n")
    with pytest.raises(MvdepthError, match=r"calib.txt: 'cam0' has 6 numbers"):
        read_pair(tmp_path / "S")
    with pytest.raises(MvdepthError, match="no Middlebury pair folders"):
        read_pairs(tmp_path / "S" / "nowhere")


def test_train_accepts_a_clean_share(tmp_path) -> None:
    from mvdepth_cli.cli import cli

    result = CliRunner().invoke(cli, ["train", "--help"])
    assert "--synthetic-clean" in result.output


def test_wide_share_of_a_synthetic_source_gives_three_times_the_baselines_of_the_same_scenes() -> None:
    from mvdepth_cli.synthetic import WIDE_BASELINE_SCALE

    src = SyntheticSource(48, 64, seed_offset=10_000_000, n_meas=(1, 1), wide_share=0.3)
    flags = [src.is_wide(i) for i in range(400)]
    assert 0.2 < np.mean(flags) < 0.4 and flags == [src.is_wide(i) for i in range(400)]
    assert flags != [src.is_clean(i) for i in range(400)]  # its own draw, not the clean one's
    plain = SyntheticSource(48, 64, seed_offset=10_000_000, n_meas=(1, 1))

    def baseline_ratios(wide: SyntheticSource) -> list[float]:  # over the first 6 wide samples
        ratios = []
        for i in [k for k, f in enumerate(flags) if f][:6]:
            a, b = plain(i), wide(i)
            np.testing.assert_allclose(a.world_T_ref, b.world_T_ref)  # the same scene and reference camera
            base = [np.linalg.norm(s.world_T_meas[0][:3, 3] - s.world_T_ref[:3, 3]) for s in (a, b)]
            ratios.append(base[1] / base[0])
        return ratios

    # the same draws, each baseline x 3, unless the wider camera left the scene and another was drawn
    assert np.median(baseline_ratios(src)) == pytest.approx(WIDE_BASELINE_SCALE, rel=1e-6)
    # another factor (`train --synthetic-wide-scale`, whose default is WIDE_BASELINE_SCALE): x that
    six = SyntheticSource(48, 64, seed_offset=10_000_000, n_meas=(1, 1), wide_share=0.3, wide_scale=6.0)
    assert np.median(baseline_ratios(six)) == pytest.approx(6.0, rel=1e-6)
    from mvdepth_cli.commands.train import command as train_command
    from mvdepth_cli.training.config import TrainConfig

    default = next(p.default for p in train_command.params if p.name == "synthetic_wide_scale")
    assert default == TrainConfig(out=Path("x")).synthetic_wide_scale == WIDE_BASELINE_SCALE
    with pytest.raises(ValueError, match="wide_scale"):
        SyntheticSource(48, 64, wide_share=0.3, wide_scale=0.0)
    with pytest.raises(ValueError, match="wide_share"):
        SyntheticSource(48, 64, wide_share=-0.1)
    with pytest.raises(ValueError, match="baseline_scale"):
        SceneGenerator(height=48, width=64, baseline_scale=0.0)


def assert_a_run_keeps_its_share(out, flag: str) -> None:
    """A tiny run with `flag` 0.5 records it in config.json; --resume refuses another value, naming
    both, and goes on without the flag."""
    import json

    from mvdepth_cli.cli import cli

    args = ["train", "--synthetic", "40", "--out", str(out), "--batch-size", "2", "--width", "0.0625", "--size",
            "64x64", "--workers", "0", "--val-every", "2", "--val-max", "2", "--checkpoint-every", "2", "--quiet"]
    assert CliRunner().invoke(cli, [*args, flag, "0.5", "--iterations", "2"]).exit_code == 0
    assert json.loads((out / "config.json").read_text())[flag[2:].replace("-", "_")] == 0.5
    r = CliRunner().invoke(cli, [*args, flag, "0.2", "--iterations", "3", "--resume"])
    assert r.exit_code != 0 and f"{flag} 0.2 (the run has 0.5)" in r.output
    assert CliRunner().invoke(cli, [*args, "--iterations", "3", "--resume"]).exit_code == 0


def test_gloss_share_of_a_synthetic_source_makes_the_same_scenes_glossy(tmp_path) -> None:
    """`gloss_share` (train --synthetic-gloss): its own seeded draw per index; a glossy index keeps the
    index's cameras and depth, and only its colours change; the run's config.json records it and a
    resumed run keeps it."""
    src = SyntheticSource(48, 64, seed_offset=10_000_000, n_meas=(1, 1), gloss_share=0.5)
    flags = [src.is_glossy(i) for i in range(400)]
    assert 0.4 < np.mean(flags) < 0.6 and flags == [src.is_glossy(i) for i in range(400)]
    assert flags != [src.is_clean(i) for i in range(400)] and flags != [src.is_wide(i) for i in range(400)]
    plain = SyntheticSource(48, 64, seed_offset=10_000_000, n_meas=(1, 1))
    changed = 0
    for i in [k for k, f in enumerate(flags) if f][:5]:
        a, b = plain(i), src(i)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
        np.testing.assert_array_equal(a.world_T_meas[0], b.world_T_meas[0])
        changed += int(not np.array_equal(a.ref_rgb, b.ref_rgb))
    assert changed >= 3
    i = flags.index(False)
    np.testing.assert_array_equal(plain(i).ref_rgb, src(i).ref_rgb)  # a matte index is the plain sample
    with pytest.raises(ValueError, match="gloss_share"):
        SyntheticSource(48, 64, gloss_share=1.5)
    assert_a_run_keeps_its_share(tmp_path / "run", "--synthetic-gloss")


def test_motion_share_of_a_synthetic_source_renders_the_same_scenes_handheld(tmp_path) -> None:
    """`motion_share` (train --synthetic-motion): its own seeded draw per index, never a clean one;
    a handheld index keeps the index's cameras and depth, only its colours change; the streak
    scales with the image width; config.json records the share and a resumed run keeps it."""
    from mvdepth_cli.synthetic import HANDHELD_MOTION_PX

    src = SyntheticSource(48, 64, seed_offset=10_000_000, n_meas=(1, 1), clean_share=0.3, motion_share=0.5)
    flags = [src.is_handheld(i) for i in range(400)]
    clean = [src.is_clean(i) for i in range(400)]
    assert 0.3 < np.mean(flags) < 0.45 and flags == [src.is_handheld(i) for i in range(400)]
    assert not any(f and c for f, c in zip(flags, clean))
    plain = SyntheticSource(48, 64, seed_offset=10_000_000, n_meas=(1, 1), clean_share=0.3)
    for i in [k for k, f in enumerate(flags) if f][:3]:
        a, b = plain(i), src(i)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
        np.testing.assert_array_equal(a.world_T_meas[0], b.world_T_meas[0])
        assert not np.array_equal(a.ref_rgb, b.ref_rgb)
    i = flags.index(False)
    np.testing.assert_array_equal(plain(i).ref_rgb, src(i).ref_rgb)
    gen = next(g for (c, w, gl, hand), g in src._gens.items() if hand)
    assert gen.motion_px == pytest.approx(HANDHELD_MOTION_PX * 64 / 320) and gen.jpeg is not None
    with pytest.raises(ValueError, match="motion_share"):
        SyntheticSource(48, 64, motion_share=-0.5)
    assert_a_run_keeps_its_share(tmp_path / "run", "--synthetic-motion")
