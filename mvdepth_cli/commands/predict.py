"""`mvdepth predict`: a thin wrapper over `mvdepth_cli.predict_files.predict_files`."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from ..predictor import DEFAULT_METHOD, METHODS
from .hybrid_options import far_guard_option
from .pose_options import pose_options


@click.command("predict")
@click.argument("ref", type=click.Path(dir_okay=False, path_type=Path))
@click.argument("meas", nargs=-1, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--poses", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Camera-to-world poses, one line per image in command-line order (7, 8, 12 or 16 numbers), "
                   "or a TUM trajectory matched to timestamp-named images.")
@click.option("--intrinsics", "intrinsics", required=True, multiple=True,
              help="K file (9 numbers or fx fy cx cy) or TUM preset fr1/fr2/fr3; once for all images or once per image.")
@click.option("--weights", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Checkpoint (default: the weights shipped for the method: --method network has its own).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("."), show_default=True)
@click.option("--method", type=click.Choice(METHODS), default=DEFAULT_METHOD, show_default=True,
              help="network (MVDepthNet alone), hybrid (the network, refined at 320x256 by SGM near its estimate "
                   "over contrast-normalised images), "
                   "planesweep (winner-take-all) or sgm (semi-global matching).")
@click.option("--cost", type=click.Choice(["ad", "contrast"]), default=None,
              help="What the hybrid or sgm matches: ad (absolute differences of the images, the network's cost "
                   "volume) or contrast (of locally contrast-normalised images) [default: the method's own: "
                   "hybrid contrast, sgm ad].")
@click.option("--occlusions", type=click.Choice(["auto", "fill", "off"]), default="auto", show_default=True,
              help="What the hybrid does with pixels no measurement image sees: auto fills them from the farther "
                   "surface beside them, with a left-right check where there is one measurement image (twice the "
                   "time there); fill: the fill without that check; off: neither.")
@far_guard_option
@click.option("--device", default="cpu", show_default=True, help="auto, cpu or cuda.")
@click.option("--precision", type=click.Choice(["auto", "fp32", "bf16", "fp16", "int8"]), default="auto",
              show_default=True,
              help="Network precision; auto = bf16 where the CPU (AMX, AVX512-BF16) or GPU computes it natively, "
                   "else fp32; int8 = the network quantized and run by onnxruntime on a CPU (the onnx extra; "
                   "quantized once, cached): faster where the CPU has no native bf16.")
@click.option("--depth-scale", type=click.FloatRange(min=0, min_open=True), default=5000.0, show_default=True,
              help="Depth PNG units per metre (5000 = TUM, 1000 = millimetres).")
@click.option("--min-confidence", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Depths whose confidence (S.confidence.png, 0-1) is below this are 0 (invalid) in the depth PNG; "
                   "the EXR keeps them.")
@pose_options
def command(ref: Path, meas: tuple[Path, ...], poses: Path, intrinsics: tuple[str, ...], weights: Path | None,
            out_dir: Path, method: str, cost: str | None, occlusions: str, far_guard: str, device: str, precision: str,
            depth_scale: float, min_confidence: float, pose_convention: str, pose_direction: str) -> None:
    """Depth map of REF from one or more MEAS images with known poses and intrinsics.

    Writes REF_STEM.invdepth.exr (1/m), REF_STEM.depth.png (uint16), REF_STEM.preview.png and
    REF_STEM.confidence.png (uint8, confidence x 255), and the reference's camera in cameras.json
    and trajectory.txt.

    Example: mvdepth predict ref.png meas1.png meas2.png --poses poses.txt --intrinsics K.txt --out out/
    """
    from ..predict_files import predict_files

    result = predict_files(ref, list(meas), poses, list(intrinsics), out_dir, weights=weights, device=device,
                           precision=precision, method=method, depth_scale=depth_scale,
                           pose_convention=pose_convention, pose_direction=pose_direction,
                           min_confidence=min_confidence, cost=cost, occlusions=occlusions,
                           far_guard=far_guard)
    inv = result.inv_depth
    ok = inv[inv > 0]
    depth = f"median depth {1.0 / float(np.median(ok)):.2f} m" if ok.size else "no valid depth"
    click.echo(f"wrote {', '.join(str(p) for p in result.outputs.paths)} ({inv.shape[1]}x{inv.shape[0]}, {depth}, "
               f"{result.timings.get('total_ms', 0):.0f} ms)")
