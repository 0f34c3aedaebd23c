#!/usr/bin/env python
"""Two builds of the compiled kernels (`mvdepth_cli/_native.c`) against each other in one process:
`Predictor.predict` of the default method on `speed.py`'s scene (320x256, two measurement frames),
the given older module and the installed one taking turns every few frames, so that both see the
same spells of a shared host. Prints the median times of each and their ratio, per part of the
refinement too, and whether the two inverse depths are identical.

Build the older module from a commit, then compare:

    git show REV:mvdepth_cli/_native.c > /tmp/old_native.c
    gcc -O3 -std=c11 -fno-math-errno -shared -fPIC $(python3-config --includes) /tmp/old_native.c \\
        -o /tmp/old_native$(python3-config --extension-suffix)
    python benchmarks/kernel_ab.py /tmp/old_native$(python3-config --extension-suffix) [--rounds 20] [--json FILE]
"""
from __future__ import annotations

import argparse
import collections
import functools
import importlib.util
import json
import time
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mvdepth_cli import methods, native, occlusion, refine
from mvdepth_cli.predictor import Predictor
from speed_parts import K, benchmark_scene, take_turns  # benchmarks/speed_parts.py, beside this script

PARTS = [(refine, "cost_volume_window"), (refine, "window_sgm_aggregate"), (refine, "select_in_window"),
         (refine, "hybrid_refine_coarse_to_fine"), (methods, "matched_images"), (occlusion, "unseen")]


def load_module(path: Path) -> Any:
    """A compiled `_native` module from a file (an older build), beside the installed one."""
    spec = importlib.util.spec_from_file_location("mvdepth_cli._native", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"{path}: not a loadable extension module")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old_module", type=Path, help="the older build of mvdepth_cli/_native")
    ap.add_argument("--rounds", type=int, default=20, help="turns of each build (4 frames a turn)")
    ap.add_argument("--precision", default="fp32")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    builds = {"old": load_module(args.old_module), "new": native.kernels()}
    if builds["new"] is None:
        raise SystemExit("the compiled kernels of this checkout are not built or switched off")
    current = ["new"]
    part_s: dict[tuple[str, str], list[float]] = collections.defaultdict(list)

    def timed(fn: Any, name: str) -> Any:
        @functools.wraps(fn)
        def wrapper(*a: Any, **kw: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                part_s[(current[0], name)].append(time.perf_counter() - t0)
        return wrapper

    for module, name in PARTS:
        setattr(module, name, timed(getattr(module, name), name))
    _, scene = benchmark_scene()
    p = Predictor(None, precision=args.precision, method="hybrid", threads=args.threads)
    outs: dict[str, np.ndarray] = {}

    def frame(name: str) -> dict[str, float]:
        native._module, current[0] = builds[name], name
        outs[name] = p.predict(scene["ref"], scene["meas"], K, scene["ref_T"], scene["meas_T"])
        return dict(p.last_timings)

    rows = take_turns({name: partial(frame, name) for name in builds}, args.rounds)
    native._module = builds["new"]
    res: dict[str, Any] = {"rounds": args.rounds, "precision": p.precision, "threads": args.threads, "builds": {}}
    for name, r in rows.items():
        med = {k: float(np.median([x[k] for x in r])) for k in r[0]}
        med["parts_ms"] = {part: float(np.median(v)) * 1e3 for (b, part), v in sorted(part_s.items()) if b == name}
        res["builds"][name] = med
    old, new = res["builds"]["old"], res["builds"]["new"]
    res["refine_new_over_old"] = new["refine_ms"] / old["refine_ms"]
    res["predict_new_over_old"] = new["wall_ms"] / old["wall_ms"]
    res["identical"] = bool(np.array_equal(outs["old"], outs["new"]))
    res["max_abs_diff_inv"] = float(np.nanmax(np.abs(outs["old"] - outs["new"])))
    for name, med in res["builds"].items():
        print(f"{name}: predict {med['wall_ms']:.1f} ms (cost volume {med['cost_volume_ms']:.1f}, network "
              f"{med['network_ms']:.1f}, refine {med['refine_ms']:.1f}); per call: " +
              ", ".join(f"{k} {v:.2f}" for k, v in med["parts_ms"].items()))
    print(f"new / old: refine {res['refine_new_over_old']:.3f}, predict {res['predict_new_over_old']:.3f}; "
          f"inverse depths identical: {res['identical']} (max |difference| {res['max_abs_diff_inv']:.2g} 1/m)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
