#!/usr/bin/env python
"""How the hybrid's windows were chosen: candidates on generated scenes of their own seeds.

Runs the shipped network once per scene (320x256, two measurement frames, scenes from seed
30,000,000 on: no training run, test or other benchmark uses them) in six kinds (`--kinds`): ordinary (sensor
noise, blur, vignetting, exposure change, as in training), light (the same effects at 20 %:
`SceneGenerator(sensor=0.2)`) and clean renderings, each also with the
measurement poses perturbed as a SLAM or VIO system's are (`training.augment.perturb_pose`: 0.2 degrees of rotation
and 5 mm of translation per axis, one sigma; the images rendered from the true poses; `--kinds` may
add clean+pose3 and light+pose3, three times those errors, and ordinary-1, clean-1, light-1, one
measurement frame instead of two: what is occluded in it has no view, and clean-wide, ordinary-wide,
clean-1-wide, baselines three times as long: several pixels of image motion between neighbouring
planes, as in stereo benchmarks; ordinary-vwide, clean-1-vwide, six times: 2-10 px a plane, as in the
Middlebury pairs), then the
refinement (`refine.hybrid_refine`) with every candidate (window, P1, P2, band), and per
image the rules "candidate A where the residual of the network's cost volume
(`classical.hybrid_statistics`) is below t1, [else B where it is below t2,] else C", each tier
more cautious than the one before (a narrower window, or the same with higher penalties). A
candidate: window (planes either side of the network's estimate), P1 and P2 (x the cost spread)
and band (the network's value kept where the refined one is more than band x it away; - = none);
`fill=t r k`: then the pixels no measurement frame sees (z-buffer tolerance t) filled from the k-th
farthest of their 8 paths' nearest seen pixels (`occlusion.fill_unseen`).
The rule of choice, fixed before:
no worse than the network alone on any of L1-rel, L1-inv and C.P. on any kind, then the highest
mean C.P. of the kinds. Prints the table (best first) and writes JSON.

    python benchmarks/hybrid_selection.py [--scenes 60] [--json out.json]
"""
from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from mvdepth_cli import classical, occlusion, refine
from mvdepth_cli.checkpoint import DEFAULT_WEIGHTS
from mvdepth_cli.methods import CONTRAST_SPREAD, HYBRID_RULE, matched_images
from mvdepth_cli.metrics import depth_metrics
from mvdepth_cli.training import augment
from mvdepth_cli.predictor import Predictor
from mvdepth_cli.synthetic import (GLOSSY_SURFACES, HANDHELD_JPEG, HANDHELD_MOTION_PX, WIDE_BASELINE_SCALE,
                                   SceneGenerator)

FIRST_SEED = 30_000_000
# (window, P1, P2, band); windows of at most +-7 planes: a wider one costs the clean image's frame
# rate more than the speed budget allows (refinement time grows with the window's planes)
CANDIDATES = [(0, 2.0, 16.0, None), (2, 2.0, 16.0, None), (3, 2.0, 16.0, None), (5, 2.0, 8.0, None),
              (7, 2.0, 8.0, None), (2, 2.0, 16.0, 0.3), (3, 2.0, 16.0, 0.3), (3, 2.0, 8.0, 0.3), (5, 2.0, 8.0, 0.3),
              (5, 2.0, 8.0, 0.5), (7, 2.0, 8.0, 0.2), (7, 2.0, 8.0, 0.3), (7, 2.0, 8.0, 0.5)]
# `--contrast` adds these, matching locally contrast-normalised images (`contrast.local_contrast`;
# penalties x 1, their unit of contrast)
CONTRAST = [(7, 2.0, 8.0, 0.5, "contrast"), (7, 2.0, 8.0, 0.3, "contrast"), (7, 2.0, 8.0, None, "contrast"),
            (7, 1.0, 4.0, 0.5, "contrast"), (7, 1.0, 4.0, None, "contrast"), (7, 0.5, 2.0, 0.5, "contrast"),
            (7, 2.0, 16.0, 0.5, "contrast"), (5, 2.0, 8.0, 0.3, "contrast"), (5, 2.0, 8.0, 0.5, "contrast"),
            (5, 1.0, 4.0, 0.5, "contrast"), (3, 2.0, 8.0, 0.3, "contrast"), (3, 2.0, 16.0, 0.3, "contrast")]
# `--wide` adds these: wider windows over contrast (slower than the speed budget allows: for the record)
WIDE = [(10, 2.0, 8.0, None, "contrast"), (10, 2.0, 8.0, 0.5, "contrast"), (15, 2.0, 8.0, None, "contrast")]
# `--coarse` adds these: +-c planes at 160x128 first, then +-w at 320x256 (the sixth entry: c)
COARSE = [(3, 2.0, 8.0, None, "contrast", 15), (3, 2.0, 8.0, 0.5, "contrast", 15), (5, 2.0, 8.0, None, "contrast", 15),
          (5, 2.0, 8.0, 0.5, "contrast", 15), (3, 2.0, 16.0, 0.5, "contrast", 15), (3, 2.0, 8.0, 0.5, "contrast", 10)]
# `--sub` adds these: the coarse-to-fine rule with labels between planes more than s px apart in
# the images (the seventh entry: s; `refine.labels_per_plane`)
SUB = [(3, 2.0, 8.0, None, "contrast", 15, 1.0), (3, 2.0, 8.0, None, "contrast", 15, 2.0),
       (3, 2.0, 8.0, None, "contrast", 15, 3.0)]
# `--smooth` adds these: that rule with more smoothing, for tiers of noisier images (higher residuals)
SMOOTH = [(3, 2.0, 16.0, None, "contrast", 15, 3.0), (3, 2.0, 32.0, None, "contrast", 15, 3.0),
          (3, 4.0, 32.0, None, "contrast", 15, 3.0)]
# `--fill` adds these: that rule, then the pixels no measurement frame sees at their refined depth
# filled from the farther surface beside them (`occlusion.fill_unseen`; the eighth entry: the
# z-buffer's tolerance, the ninth: the rank among 8 paths' values, 0 = the farthest)
FILL = [(3, 2.0, 8.0, None, "contrast", 15, 3.0, tol, rank) for tol in (0.02, 0.05, 0.1) for rank in (0, 1, 2)]
# `--fill-tight` adds these: lower tolerances than FILL's lowest, the best of that grid
FILL_TIGHT = [(3, 2.0, 8.0, None, "contrast", 15, 3.0, tol, 1) for tol in (0.0, 0.01)]
# `--lr` adds these: that rule with the fill (1 %, rank 1: chosen with `--fill-tight`), and with one
# measurement frame a left-right check too (`occlusion.inconsistent`; the tenth entry: its tolerance
# in pixels). With two measurement frames they are that rule exactly (the check needs one), so run
# them on one-frame kinds.
LR = [(3, 2.0, 8.0, None, "contrast", 15, 3.0, 0.01, 1, px) for px in (0.5, 1.0, 2.0)]
# `--fast` adds these: the shipped rule's fill (1 %, rank 1) after a narrower coarse stage (+-7,
# +-10 planes at 160x128) or none (the sixth entry 0: +-3 planes at 320x256 only), for a network
# whose estimate is close enough that the coarse stage's reach buys little (cheaper refinement)
FAST = [(3, 2.0, 8.0, None, "contrast", c, 3.0, 0.01, 1) for c in (0, 7, 10, 15)]
# `--low-penalties` adds these: where the images match exactly, less smoothing is more precise on
# generated scenes (an experiment, not the shipped rule: MODEL_CARD.md, "Low penalties")
LOW_PENALTIES = [(7, 0.5, 2.0, 0.5), (7, 0.5, 2.0, 0.3), (7, 0.5, 3.0, 0.5), (7, 0.5, 4.0, 0.5), (7, 1.0, 4.0, 0.5),
                 (7, 1.0, 4.0, 0.3), (5, 0.5, 2.0, 0.3), (5, 1.0, 4.0, 0.3)]
# flag -> (candidates it adds, its help), in the order they join CANDIDATES
OPTIONAL_CANDIDATES = {
    "low-penalties": (LOW_PENALTIES, "also the candidates of lower P1 / P2 (`LOW_PENALTIES`; an experiment)"),
    "contrast": (CONTRAST, "also the candidates matching contrast-normalised images (`CONTRAST`)"),
    "wide": (WIDE, "also wider windows over contrast and SGM over the whole contrast volume (`WIDE`)"),
    "coarse": (COARSE, "also coarse-to-fine candidates over contrast (`COARSE`)"),
    "sub": (SUB, "also the coarse-to-fine rule with labels between planes (`SUB`)"),
    "smooth": (SMOOTH, "also that rule with higher penalties (`SMOOTH`), for tiers of noisier images"),
    "fill": (FILL, "also that rule with the fill of pixels no measurement frame sees (`FILL`)"),
    "fill-tight": (FILL_TIGHT, "also the fill with tolerances below 2 %% (`FILL_TIGHT`)"),
    "fast": (FAST, "also the fill after a narrower coarse stage or none (`FAST`)"),
    "lr": (LR, "also the fill with a left-right check for one measurement frame (`LR`; one-frame kinds)"),
}
THRESHOLDS = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5)
KINDS = ("ordinary", "clean", "light", "ordinary+pose", "clean+pose", "light+pose")  # the choice's
ONE_FRAME = "-1"  # a kind's suffix for one measurement frame instead of two (occlusions one side has no view of)
WIDE_BASELINE = "-wide"  # a kind's suffix for baselines x WIDE_BASELINE_SCALE (`SceneGenerator(baseline_scale=...)`)
# and for baselines x VERY_WIDE_SCALE: 2-10 px between planes at 320x256, as in the Middlebury pairs
# (median 4.6 px a plane)
VERY_WIDE_BASELINE = "-vwide"
VERY_WIDE_SCALE = 6.0
BASELINE_SUFFIXES = {WIDE_BASELINE: WIDE_BASELINE_SCALE, VERY_WIDE_BASELINE: VERY_WIDE_SCALE}  # suffix -> factor
# a kind's marker (before any "+pose" and "-1") for GLOSSY_SURFACES of the surfaces glossy
# (`SceneGenerator(gloss=...)`: view-dependent reflections of lights and bright environment lobes)
GLOSS = "-gloss"
# a kind's marker (before any "+pose" and "-1") for handheld capture: every frame with a motion
# streak of up to HANDHELD_MOTION_PX pixels at 320x256 in a direction of its own and stored as JPEG
# of a quality in HANDHELD_JPEG (`SceneGenerator(motion_px=..., jpeg=...)`)
MOTION = "-motion"
MORE_KINDS = ("clean+pose3", "light+pose3", "ordinary-1", "clean-1", "light-1", "clean-wide", "ordinary-wide",
              "clean-1-wide", "ordinary-vwide", "clean-1-vwide", "ordinary-gloss", "clean-gloss", "light-gloss",
              "ordinary-gloss+pose", "clean-gloss-1", "ordinary-motion", "light-motion", "ordinary-motion+pose",
              "ordinary-motion-1", "light-motion-gloss")  # --kinds may add them
LIGHT_SENSOR = 0.2  # `SceneGenerator(sensor=...)` of the light kind: its median residual ~0.25, between the others
# degrees of rotation, metres of translation per axis (one sigma): a good SLAM / VIO system's
# errors ("+pose") and three times those ("+pose3": a weaker one, or a headset's tracking)
POSE_NOISE = {"+pose": (0.2, 0.005), "+pose3": (0.6, 0.015)}


def candidate_name(window: int, p1: float, p2: float, band: float | None, cost: str = "ad", coarse: int = 0,
                   sub_px: float | None = None, fill_tol: float | None = None, fill_rank: int = 1,
                   lr_px: float | None = None) -> str:
    return f"w{window}/P1={p1:g}/P2={p2:g}/band={'-' if band is None else f'{band:g}'}" + \
        ("" if cost == "ad" else f"/{cost}") + (f"/coarse={coarse}" if coarse else "") + \
        (f"/sub={sub_px:g}px" if sub_px else "") + ("" if fill_tol is None else f"/fill={fill_tol:g}r{fill_rank}") + \
        ("" if lr_px is None else f"/lr={lr_px:g}px")
KEYS = ("l1_rel", "l1_inv", "cp")
# the rules shipped before (printed whatever their rank): over the network's costs, then over contrast
PREVIOUS = ("w7/P1=2/P2=8/band=0.5 if residual < 0.25 else w5/P1=2/P2=8/band=0.3 if residual < 0.5 "
            "else w0/P1=2/P2=16/band=-",
            "w7/P1=2/P2=8/band=-/contrast if residual < 0.3 else w7/P1=2/P2=16/band=0.5/contrast if residual < 0.5 "
            "else w5/P1=2/P2=8/band=0.5/contrast")


WHOLE_METHODS: dict[str, Predictor] = {}  # candidates run as the whole method (`LR`), by name


def kind_generator(kind: str) -> SceneGenerator:
    """The 320x256 generator of a kind (`KINDS`, `MORE_KINDS`): its sensor, frames, baselines, gloss
    and handheld motion."""
    gloss = GLOSSY_SURFACES if GLOSS in kind else 0.0
    handheld = MOTION in kind
    kind = kind.replace(GLOSS, "").replace(MOTION, "")
    suffix = next((s for s in BASELINE_SUFFIXES if kind.endswith(s)), "")
    n_meas = 1 if kind.removesuffix(suffix).endswith(ONE_FRAME) else 2
    return SceneGenerator(height=256, width=320, n_meas=(n_meas, n_meas), clean=kind.startswith("clean"),
                          sensor=LIGHT_SENSOR if kind.startswith("light") else 1.0,
                          baseline_scale=BASELINE_SUFFIXES.get(suffix, 1.0), gloss=gloss,
                          motion_px=HANDHELD_MOTION_PX if handheld else 0.0,
                          jpeg=HANDHELD_JPEG if handheld else None)


def kind_sample(kind: str, gen: SceneGenerator, seed: int) -> tuple[Any, list[np.ndarray]]:
    """(the scene of `seed`, its measurement poses as the method is given them: perturbed for the
    "+pose" kinds, from a generator seeded by `seed`)."""
    s = gen.sample(seed)
    meas_T = list(s.world_T_meas)
    if "+" in kind:
        rng = np.random.default_rng(seed)
        meas_T = [augment.perturb_pose(T, rng, *POSE_NOISE[kind[kind.index("+"):]]) for T in meas_T]
    return s, meas_T


def scene_rows(kind: str, n: int, net: Predictor, sgm: Predictor, candidates: list[tuple],
               sgm_contrast: Predictor | None = None, weights: Path | None = None) -> list[dict]:
    """Per scene: the residual, and the metrics of the network (`net`, of `weights`), SGM and every
    fixed candidate."""
    gen = kind_generator(kind)
    rows = []
    for i in tqdm(range(n), desc=kind, unit="scene"):
        s, meas_T = kind_sample(kind, gen, FIRST_SEED + i)
        args = (s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, meas_T)
        ref_norm, cost = net.cost_volume(*args)
        prior = cv2.resize(net.infer(ref_norm, cost), (320, 256), interpolation=cv2.INTER_LINEAR)
        spread, residual = classical.hybrid_statistics(np.ascontiguousarray(cost))
        imgs, homs = sgm.views([s.ref_rgb, *s.meas_rgbs], [s.K] * (1 + len(meas_T)), [s.world_T_ref, *meas_T], 320,
                               256, "pixel")

        def metrics(inv: np.ndarray) -> list[float]:
            m = depth_metrics(1.0 / inv, s.depth_m)
            return [float(m[k]) for k in KEYS]

        row = {"kind": kind, "residual": residual, "network": metrics(prior),
               "sgm": metrics(sgm.predict(*args))}
        if any(c[-1] == "contrast" and c[0] > 7 for c in candidates):  # --wide: SGM over every plane
            row["sgm-contrast"] = metrics(sgm_contrast.predict(*args))
        contrast_imgs = matched_images(imgs, "contrast")
        if any(c[5:] and c[5] for c in candidates):  # coarse-to-fine candidates: the half-size images too
            small, small_homs = sgm.views([s.ref_rgb, *s.meas_rgbs], [s.K] * (1 + len(meas_T)),
                                          [s.world_T_ref, *meas_T], 160, 128, "pixel")
            small = matched_images(small, "contrast")
        refined: dict[tuple, np.ndarray] = {}  # a refinement, by its first seven entries: fills share it
        for window, p1, p2, band, *more in candidates:
            cost, coarse, sub_px, fill_tol, fill_rank, lr_px = (more + ["ad", 0, None, None, 1, None][len(more):])[:6]
            ad = cost == "ad"
            if lr_px is not None:  # the check estimates the measurement view too: the whole method
                name = candidate_name(window, p1, p2, band, cost, coarse, sub_px, fill_tol, fill_rank, lr_px)
                assert fill_rank == HYBRID_RULE[0].fill_rank, "Predictor takes the rule's fill rank"
                if name not in WHOLE_METHODS:
                    WHOLE_METHODS[name] = Predictor(
                        weights=weights, method="hybrid", threads=sgm.threads, hybrid_window=window, hybrid_p2=p2, hybrid_band=band,
                        sgm_p1=p1, hybrid_cost=cost, hybrid_coarse=coarse, hybrid_sub_px=sub_px or 0,
                        hybrid_fill=fill_tol, hybrid_lr_px=lr_px)
                row[name] = metrics(WHOLE_METHODS[name].estimate(*args)[0])
                continue
            key = (window, p1, p2, band, cost, coarse, sub_px)
            if key in refined:
                out = refined[key]
            elif coarse:
                out = refine.hybrid_refine_coarse_to_fine(
                    (contrast_imgs[0], contrast_imgs[1:], homs), (small[0], small[1:], small_homs), sgm.inv_depths,
                    prior, CONTRAST_SPREAD, coarse, window, p1, p2, band=band, sub_px=sub_px)
            else:
                out = refine.hybrid_refine(*((imgs[0], imgs[1:]) if ad else (contrast_imgs[0], contrast_imgs[1:])),
                                           homs, sgm.inv_depths, prior, spread if ad else CONTRAST_SPREAD, window, p1,
                                           p2, band=band, sub_px=sub_px)
            refined[key] = out
            if fill_tol is not None:
                out = occlusion.fill_unseen(out, sgm.inv_depths, homs, [img.shape[:2] for img in imgs[1:]], fill_tol,
                                            fill_rank)
            row[candidate_name(window, p1, p2, band, cost, coarse, sub_px, fill_tol, fill_rank)] = metrics(out)
        rows.append(row)
    return rows


def boldness(name: str) -> tuple[float, float, float]:
    """(window, -P2, -P1) of a candidate's name: a rule's tiers go from the boldest (widest window,
    lowest penalties) for the cleanest images to ever more cautious ones."""
    window, p1, p2 = (float(part.split("=")[-1]) for part in name[1:].split("/")[:3])
    coarse = float(name.split("/coarse=")[1].split("/")[0]) if "/coarse=" in name else 0.0  # the planes it searches
    return max(window, coarse), -p2, -p1


def tiered_rules(rows: list[dict], fixed: list[str], kinds: tuple[str, ...]) -> dict[str, dict[str, list[float]]]:
    """Mean metrics per kind of every rule "A if residual < t1 [else B if residual < t2] else C" with
    each tier more cautious than the last (`boldness`: the boldest for the cleanest images)."""
    by_kind = {kind: ([r for r in rows if r["kind"] == kind]) for kind in kinds}
    residual = {k: np.array([r["residual"] for r in rs]) for k, rs in by_kind.items()}
    values = {k: {n: np.array([r[n] for r in rs]) for n in fixed} for k, rs in by_kind.items()}
    rules: list[tuple[list[tuple[float, str]], str]] = []
    for wide, narrow in itertools.product(fixed, fixed):
        if boldness(wide) <= boldness(narrow):
            continue
        rules += [([(t, wide)], narrow) for t in THRESHOLDS]
        for mid in fixed:
            if boldness(wide) > boldness(mid) > boldness(narrow):
                rules += [([(t1, wide), (t2, mid)], narrow) for t1, t2 in itertools.combinations(THRESHOLDS, 2)]
    out = {}
    for tiers, last in rules:
        name = "".join(f"{c} if residual < {t:g} else " for t, c in tiers) + last
        entry = {}
        for k in kinds:
            chosen, left = np.zeros((len(residual[k]), 3)), np.ones(len(residual[k]), bool)
            for t, c in tiers:
                take = left & (residual[k] < t)
                chosen[take], left = values[k][c][take], left & ~take
            chosen[left] = values[k][last][left]
            entry[k] = chosen.mean(0).tolist()
        out[name] = entry
    return out


def rank_and_print(table: dict[str, dict[str, list[float]]], fixed: list[str],
                   kinds: tuple[str, ...]) -> tuple[str, set[str]]:
    """Prints the candidates best first (the fixed ones, the previous rule and the 15 best allowed);
    -> (the choice of the rule, the names printed)."""
    net_row = table["network"]

    def allowed(entry: dict[str, list[float]]) -> bool:
        return all(entry[k][0] <= net_row[k][0] and entry[k][1] <= net_row[k][1] and entry[k][2] >= net_row[k][2]
                   for k in kinds)

    def mean_cp(entry: dict[str, list[float]]) -> float:
        return float(np.mean([entry[k][2] for k in kinds]))

    ranked = sorted(table.items(), key=lambda kv: -mean_cp(kv[1]))
    width = max(len(name) for name, e in ranked[:200])
    print(f"{'candidate':{width}s} rule  " + "   ".join(f"{k}: L1-rel L1-inv C.P." for k in kinds) + "   mean C.P.")
    shown, listed = 0, set()
    for name, e in ranked:
        if name in ("network", "sgm", "sgm-contrast", *PREVIOUS) or name in fixed or (allowed(e) and shown < 15):
            shown += name not in ("network", "sgm", "sgm-contrast") and name not in fixed
            listed.add(name)
            print(f"{name:{width}s} {'ok' if allowed(e) else '--':4s}  "
                  + "   ".join(f"{e[k][0]:.4f} {e[k][1]:.4f} {e[k][2]:5.1f}" for k in kinds) + f"   {mean_cp(e):6.2f}")
    return next((name for name, e in ranked if allowed(e) and name not in ("network", "sgm-contrast")),
                "network"), listed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=60)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--weights", type=Path, default=None,
                        help="The network's checkpoint (default: the shipped model). --rows of another network's "
                             "run must not be given with it.")
    parser.add_argument("--rows", type=Path, default=None,
                        help="Per-scene metrics: read from this file where it has them (the rules only are "
                             "redone), the missing kinds run and added to it.")
    parser.add_argument("--kinds", default=",".join(KINDS),
                        help=f"comma-separated kinds (default: the choice's six; more: {', '.join(MORE_KINDS)})")
    for flag, (_, help_text) in OPTIONAL_CANDIDATES.items():
        parser.add_argument(f"--{flag}", action="store_true", help=help_text)
    args = parser.parse_args()
    candidates = CANDIDATES + [c for flag, (more, _) in OPTIONAL_CANDIDATES.items()
                               if getattr(args, flag.replace("-", "_")) for c in more]
    kinds = tuple(args.kinds.split(","))
    if unknown := set(kinds) - set(KINDS + MORE_KINDS):
        parser.error(f"unknown kinds: {sorted(unknown)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    rows = json.loads(args.rows.read_text()) if args.rows and args.rows.is_file() else []
    fixed = [candidate_name(*c) for c in candidates]
    # a kind is run again where it is absent or its rows lack a candidate (--rows of a run without
    # --low-penalties, read with it)
    missing = [kind for kind in kinds
               if not any(r["kind"] == kind and all(n in r for n in fixed) for r in rows)]
    rows = [r for r in rows if r["kind"] not in missing]
    if missing:
        # the hybrid's prior: the default's weights, not the network alone's own (`shipped_weights`)
        net = Predictor(weights=args.weights or DEFAULT_WEIGHTS, method="network", threads=args.threads)
        sgm = Predictor(method="sgm", threads=args.threads)
        sgm_contrast = Predictor(method="sgm", sgm_cost="contrast", threads=args.threads)
        rows += [r for kind in missing for r in scene_rows(kind, args.scenes, net, sgm, candidates, sgm_contrast,
                                                                  args.weights)]
        if args.rows:
            args.rows.write_text(json.dumps(rows))
    table: dict[str, dict[str, list[float]]] = {}
    extra = ["sgm-contrast"] if rows and all("sgm-contrast" in r for r in rows) else []
    for name in ["network", "sgm", *extra, *fixed]:
        table[name] = {kind: np.mean([r[name] for r in rows if r["kind"] == kind], 0).tolist()
                       for kind in kinds}
    rows = [r for r in rows if r["kind"] in kinds]
    table.update(tiered_rules(rows, fixed, kinds))
    best, listed = rank_and_print(table, fixed, kinds)
    residuals = {kind: np.percentile([r["residual"] for r in rows if r["kind"] == kind], [5, 50, 95]).tolist()
                 for kind in kinds}
    print(f"chosen by the rule: {best}")
    print("residual 5/50/95th percentiles: " + ", ".join(f"{k} {np.round(residuals[k], 3).tolist()}" for k in kinds))
    print(f"{len(rows)} scenes in {time.perf_counter() - t0:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({"first_seed": FIRST_SEED, "scenes_per_kind": args.scenes, "kinds": list(kinds),
                                         "chosen": best,
                                         "residual_percentiles": residuals,
                                         "table": {n: e for n, e in table.items()
                                                   if n in ("network", "sgm", *extra, *fixed) or n in listed}},
                                        indent=1))


if __name__ == "__main__":
    main()
