"""depth_io: round trips, conversions, clear read errors and atomic writes."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvdepth_cli import depth_io, image_header, native
from mvdepth_cli.depth_io import ConversionWarning
from mvdepth_cli.errors import MvdepthError


def _one_line(err: BaseException, path: Path) -> str:
    msg = str(err)
    assert "\n" not in msg and str(path) in msg
    return msg


def test_rgb_png_round_trip_keeps_rgb_order(tmp_path: Path) -> None:
    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[..., 0] = 200  # pure red
    depth_io.write_png_rgb(tmp_path / "red.png", rgb)
    bgr = cv2.imread(str(tmp_path / "red.png"))
    assert bgr[0, 0].tolist() == [0, 0, 200]
    assert np.array_equal(depth_io.read_rgb(tmp_path / "red.png"), rgb)


def test_read_rgb_converts_16bit_and_warns(tmp_path: Path) -> None:
    bgr16 = np.zeros((2, 2, 3), np.uint16)
    bgr16[..., 2] = [[65535, 257], [0, 32896]]  # R channel (BGR order on disk)
    cv2.imwrite(str(tmp_path / "c16.png"), bgr16)
    with pytest.warns(ConversionWarning, match="converted 16-bit to 8-bit"):
        rgb = depth_io.read_rgb(tmp_path / "c16.png")
    assert rgb.dtype == np.uint8 and rgb.shape == (2, 2, 3)
    assert rgb[..., 0].tolist() == [[255, 1], [0, 128]]
    assert rgb[..., 1:].max() == 0


def test_read_rgb_greyscale_replicated_and_alpha_dropped(tmp_path: Path) -> None:
    grey = np.array([[10, 20], [30, 40]], np.uint8)
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    with pytest.warns(ConversionWarning, match="greyscale"):
        rgb = depth_io.read_rgb(tmp_path / "g.png")
    assert rgb.shape == (2, 2, 3) and all(np.array_equal(rgb[..., c], grey) for c in range(3))
    bgra = np.dstack([np.full((2, 2), v, np.uint8) for v in (1, 2, 3, 4)])
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    assert depth_io.read_rgb(tmp_path / "a.png")[0, 0].tolist() == [3, 2, 1]


@pytest.mark.parametrize("content, problem", [
    (None, "not found"),
    (b"", "empty"),
    (b"this is a text file, not a picture", "not a readable image"),
])
def test_read_rgb_bad_files(tmp_path: Path, content: bytes | None, problem: str) -> None:
    path = tmp_path / "bad.png"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(MvdepthError, match=problem) as info:
        depth_io.read_rgb(path)
    _one_line(info.value, path)


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_read_rgb_truncated(tmp_path: Path, ext: str) -> None:
    image = (np.arange(64 * 48 * 3) % 251).astype(np.uint8).reshape(48, 64, 3)
    data = cv2.imencode(ext, image)[1].tobytes()
    path = tmp_path / f"cut{ext}"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(MvdepthError, match="truncated") as info:
        depth_io.read_rgb(path)
    _one_line(info.value, path)


def test_exr_round_trip_and_channels(tmp_path: Path) -> None:
    inv = np.array([[0.5, 1.0, 0.0], [np.inf, 0.25, 2.0]], np.float32)
    depth_io.write_exr(tmp_path / "a.exr", inv)
    back = depth_io.read_exr(tmp_path / "a.exr")
    assert back.dtype == np.float32 and np.array_equal(back, inv)
    depth_io.write_exr(tmp_path / "z.exr", inv * 2, channel="Z")
    assert np.array_equal(depth_io.read_exr(tmp_path / "z.exr"), inv * 2)
    with pytest.raises(MvdepthError, match="no channel 'Y'"):
        depth_io.read_exr(tmp_path / "z.exr", channel="Y")


@pytest.mark.parametrize("shape, channel", [((3, 4), "Y"), ((256, 320), "Y"), ((1, 1), "Y"), ((7, 301), "depth")])
def test_write_exr_is_one_uncompressed_float_channel(tmp_path: Path, shape: tuple[int, int], channel: str) -> None:
    import OpenEXR

    pixels = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    pixels.flat[0], pixels.flat[-1] = np.nan, np.inf
    path = tmp_path / "a.exr"
    depth_io.write_exr(path, pixels.astype(np.float64), channel)  # float64 in, float32 out
    with OpenEXR.File(str(path)) as exr:  # the header is the file's: read it while it is open
        header = exr.header()
        assert header["compression"] == OpenEXR.NO_COMPRESSION and header["type"] == OpenEXR.scanlineimage
        assert [c.name for c in header["channels"]] == [channel]
    assert np.array_equal(depth_io.read_exr(path, channel), pixels, equal_nan=True)
    with pytest.raises(ValueError, match="empty"):
        depth_io.write_exr(tmp_path / "b.exr", np.zeros((0, 4), np.float32))
    assert os.listdir(tmp_path) == ["a.exr"]


def test_read_exr_corrupt(tmp_path: Path) -> None:
    path = tmp_path / "x.exr"
    path.write_bytes(b"\x76\x2f\x31\x01 garbage")
    with pytest.raises(MvdepthError, match="not a readable EXR") as info:
        depth_io.read_exr(path)
    _one_line(info.value, path)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_depth_png_codes_invalid_and_overflow(tmp_path: Path, backend: str, dtype: type) -> None:
    depth = np.array([[1.0, 0.0, np.nan, -2.0], [np.inf, 13.107, 13.108, 1e-5]], dtype)
    n_unfit = depth_io.write_depth_png(tmp_path / "d.png", depth, scale=5000.0)
    codes = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert codes.dtype == np.uint16
    # 13.107 m -> 65535 fits; 13.108 m -> 65540 does not; 1e-5 m -> code 0 does not either
    assert codes.tolist() == [[5000, 0, 0, 0], [0, 65535, 0, 0]]
    assert n_unfit == 2
    back = depth_io.read_depth_png(tmp_path / "d.png", scale=5000.0)
    assert back.dtype == np.float32
    assert np.allclose(back, [[1.0, 0, 0, 0], [0, 13.107, 0, 0]])


def test_read_depth_png_invalid_values_and_scale(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "mm.png"), np.array([[1000, 65535, 0, 2500]], np.uint16))
    depth = depth_io.read_depth_png(tmp_path / "mm.png", scale=1000.0, invalid_values=(0, 65535))
    assert depth.tolist() == [[1.0, 0.0, 0.0, 2.5]]


def test_read_depth_png_refuses_8bit(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "d8.png"), np.full((3, 3), 7, np.uint8))
    with pytest.raises(MvdepthError, match="16-bit single-channel.*8-bit") as info:
        depth_io.read_depth(tmp_path / "d8.png")
    _one_line(info.value, tmp_path / "d8.png")


def test_read_depth_dispatch_npy_exr(tmp_path: Path) -> None:
    depth = np.array([[1.5, np.nan], [-1.0, 3.0]], np.float32)
    np.save(tmp_path / "d.npy", depth.astype(np.float64))
    depth_io.write_exr(tmp_path / "d.exr", depth)
    for name in ("d.npy", "d.exr"):
        assert depth_io.read_depth(tmp_path / name).tolist() == [[1.5, 0.0], [0.0, 3.0]]
    np.save(tmp_path / "cube.npy", np.zeros((2, 2, 2)))
    with pytest.raises(MvdepthError, match="H x W"):
        depth_io.read_depth(tmp_path / "cube.npy")
    with pytest.raises(MvdepthError, match="unsupported depth file type"):
        depth_io.read_depth(tmp_path / "d.tif")


def test_read_prediction_kinds(tmp_path: Path) -> None:
    inv = np.array([[0.5, 0.0], [-1.0, 4.0]], np.float32)
    depth_io.write_exr(tmp_path / "s.invdepth.exr", inv)
    assert depth_io.read_prediction(tmp_path / "s.invdepth.exr").tolist() == [[2.0, 0.0], [0.0, 0.25]]
    depth_io.write_depth_png(tmp_path / "s.depth.png", np.array([[2.0, 0.0], [0.0, 0.25]]))
    assert depth_io.read_prediction(tmp_path / "s.depth.png").tolist() == [[2.0, 0.0], [0.0, 0.25]]
    depth_io.write_exr(tmp_path / "plain.exr", inv)
    with pytest.raises(MvdepthError, match="cannot tell depth from inverse depth"):
        depth_io.read_prediction(tmp_path / "plain.exr")
    assert depth_io.read_prediction(tmp_path / "plain.exr", kind="depth").tolist() == [[0.5, 0.0], [0.0, 4.0]]


def test_resize_nearest_pixel_centres() -> None:
    a = np.arange(16).reshape(4, 4)
    assert depth_io.resize_nearest(a, 2, 2).tolist() == [[5, 7], [13, 15]]
    assert depth_io.resize_nearest(np.array([[1, 2]]), 2, 4).tolist() == [[1, 1, 2, 2], [1, 1, 2, 2]]


def test_colorize_and_preview(tmp_path: Path) -> None:
    rgb = depth_io.colorize(np.array([[0.0, 1.0, np.nan]]), 0.0, 1.0)
    turbo = cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_TURBO)[0, :, ::-1]
    assert rgb[0, :2].tolist() == turbo.tolist() and rgb[0, 2].tolist() == [0, 0, 0]
    depth_io.write_preview_png(tmp_path / "p.png", np.array([[0.0, 0.5], [1.0, 2.0]], np.float32))
    preview = depth_io.read_rgb(tmp_path / "p.png")
    assert preview.shape == (2, 2, 3) and preview[0, 0].tolist() == [0, 0, 0]


def test_preview_is_a_palette_png_of_255_turbo_levels_and_black(tmp_path: Path, backend: str) -> None:
    inv = np.array([[0.0, 0.2, 1.0], [3.0, np.nan, -1.0]], np.float32)
    # level = round(254 v), clipped to 0-254 (3.0 is above vmax); invalid (nan, <= 0) -> 255 = black
    assert depth_io.preview_levels(inv, vmin=0.0, vmax=1.0).tolist() == [[255, 51, 254], [254, 255, 255]]
    depth_io.write_preview_png(tmp_path / "p.png", inv, vmin=0.0, vmax=1.0)
    data = (tmp_path / "p.png").read_bytes()
    assert data[12:16] == b"IHDR" and data[24:26] == bytes([8, 3])  # 8-bit palette
    turbo = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    # level k shows turbo entry round(k * 255 / 254): both ends of the colour map are kept
    expected = [[[0, 0, 0], turbo[51], turbo[255]], [turbo[255], [0, 0, 0], [0, 0, 0]]]
    assert depth_io.read_rgb(tmp_path / "p.png").tolist() == np.array(expected).tolist()
    big = np.random.default_rng(0).uniform(0.1, 2.0, (97, 131)).astype(np.float32)
    depth_io.write_preview_png(tmp_path / "big.png", big)
    levels = depth_io.preview_levels(big)
    assert levels.min() == 0 and levels.max() == 254  # the 1st-99th percentile range spans the levels
    colours = turbo[np.rint(np.arange(255) * 255 / 254).astype(int)]
    assert np.array_equal(depth_io.read_rgb(tmp_path / "big.png"), colours[levels])
    image = pytest.importorskip("PIL.Image")  # a second decoder agrees, where installed
    with image.open(tmp_path / "big.png") as im:
        assert im.mode == "P" and np.array_equal(np.asarray(im.convert("RGB")), colours[levels])


def test_compiled_depth_conversions_equal_numpy_bit_for_bit() -> None:
    if not native.available():
        pytest.skip("the compiled kernels were not built")
    rng = np.random.default_rng(0)
    inv = rng.uniform(-0.5, 3.0, (61, 83)).astype(np.float32)
    inv[rng.random(inv.shape) < 0.05] = np.nan
    inv[0, :5] = [np.inf, -np.inf, 1e-39, 0.0, 3e38]  # 1 / a subnormal overflows to inf: invalid
    results = {}
    for on in (True, False):
        with native.using(on):
            depth = depth_io.inverse_to_depth(inv)
            results[on] = (depth, *depth_io.depth_to_uint16(depth, 5000.0), *depth_io.depth_to_uint16(depth, 1e5),
                           depth_io.preview_levels(inv), depth_io.preview_levels(inv, 0.2, 1.7))
    for a, b in zip(results[True], results[False]):
        assert np.array_equal(a, b) and np.asarray(a).dtype == np.asarray(b).dtype
    assert results[True][0][0, :5].tolist() == [0.0, 0.0, 0.0, 0.0, 1 / np.float32(3e38)]
    assert results[True][4] > 0  # some depths were too far for uint16 at scale 1e5


def test_write_ply_binary(tmp_path: Path) -> None:
    points = np.array([[1, 2, 3], [-1, 0.5, 9]], np.float32)
    colors = np.array([[255, 0, 7], [1, 2, 3]], np.uint8)
    depth_io.write_ply(tmp_path / "c.ply", points, colors)
    data = (tmp_path / "c.ply").read_bytes()
    header, body = data.split(b"end_header\n")
    assert b"binary_little_endian" in header and b"element vertex 2" in header
    rows = np.frombuffer(body, dtype=[("p", "<f4", 3), ("c", "u1", 3)])
    assert np.array_equal(rows["p"], points) and np.array_equal(rows["c"], colors)


def test_atomic_write_failure_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "out.png"
    target.write_bytes(b"old")

    def broken_encoder(*args, **kwargs):
        raise RuntimeError("simulated encoder failure")

    monkeypatch.setattr(depth_io.cv2, "imencode", broken_encoder)
    with pytest.raises(MvdepthError, match="cannot write: simulated encoder failure") as info:
        depth_io.write_depth_png(target, np.ones((4, 4)))
    _one_line(info.value, target)
    assert os.listdir(tmp_path) == ["out.png"] and target.read_bytes() == b"old"


def test_atomic_write_disk_full_and_unwritable(tmp_path: Path) -> None:
    target = tmp_path / "full.exr"
    with pytest.raises(MvdepthError, match="cannot write: No space left") as info:
        with depth_io.atomic_path(target) as tmp:
            tmp.write_bytes(b"partial")
            raise OSError(28, "No space left on device")
    _one_line(info.value, target)
    assert os.listdir(tmp_path) == []
    with pytest.raises(MvdepthError, match="cannot write") as info:
        depth_io.write_exr(tmp_path / "missing_dir" / "a.exr", np.ones((2, 2)))
    _one_line(info.value, tmp_path / "missing_dir" / "a.exr")


def test_atomic_write_replaces_and_keeps_permissions(tmp_path: Path) -> None:
    target = tmp_path / "t.txt"
    depth_io.write_text(target, "one")
    depth_io.write_text(target, "two")
    assert target.read_text() == "two" and os.listdir(tmp_path) == ["t.txt"]
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(target).st_mode & 0o777 == 0o666 & ~umask  # as open() would, not mkstemp's 0600


def test_exif_orientation_is_reported_as_ignored(tmp_path) -> None:
    import struct

    jpg = cv2.imencode(".jpg", np.full((36, 54, 3), 90, np.uint8))[1].tobytes()
    tiff = b"MM\x00\x2a" + struct.pack(">I", 8) + struct.pack(">H", 1) + struct.pack(">HHIHH", 0x0112, 3, 1, 6, 0) \
        + struct.pack(">I", 0)
    app1 = b"Exif\x00\x00" + tiff
    path = tmp_path / "phone.jpg"
    path.write_bytes(jpg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpg[2:])
    assert image_header.read_header(path).orientation == 6
    with pytest.warns(depth_io.ConversionWarning, match=r"phone\.jpg: its EXIF orientation \(6: rotated 90 degrees "
                                                        r"clockwise for display\) is ignored.*54x36"):
        rgb = depth_io.read_rgb(path)
    assert rgb.shape == (36, 54, 3)  # as stored
    plain = tmp_path / "plain.jpg"
    plain.write_bytes(jpg)
    assert image_header.read_header(plain).orientation == 1
