"""Procedural posed RGB-D training scenes (torch, vectorised, seeded): `SceneGenerator(...).sample(seed)`."""
from mvdepth_cli.synthetic.cameras import WIDE_BASELINE_SCALE
from mvdepth_cli.synthetic.generator import HANDHELD_JPEG, HANDHELD_MOTION_PX, SceneGenerator, SyntheticSample
from mvdepth_cli.synthetic.scenes import GLOSSY_SURFACES

__all__ = ["SceneGenerator", "SyntheticSample", "WIDE_BASELINE_SCALE", "GLOSSY_SURFACES", "HANDHELD_MOTION_PX",
           "HANDHELD_JPEG"]
