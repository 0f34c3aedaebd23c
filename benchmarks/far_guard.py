#!/usr/bin/env python
"""The hybrid's far guard: candidates of `far_band` scored by the rule fixed before, on generated scenes.

The rule, its candidates and kinds are read from `benchmarks/results/far_guard_rule.json` (written
and committed before anything was scored). Per scene (seeds 20,000,000 on, as
`synthetic_accuracy.py`; 320x256, `--weights`, by default the shipped ones), the hybrid without a
far guard (`hybrid_far_band=0`: the rule before it, "shipped" in the table) runs once, and each
candidate is that output with the network's estimate kept where the result's inverse depth is
below (1 - far_band) x it (`refine.far_guarded`): exactly what `Predictor(hybrid_far_band=...)`
returns at 320x256, which the first `--check` scenes of every kind assert. The recorded run
(`results/far_guard.json`) had stage 5's weights, shipped until stage 11 replaced them. Prints the table and
the decision, writes JSON. The real data of shared/data chooses nothing.

    python benchmarks/far_guard.py [--scenes 60] [--check 2] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from mvdepth_cli import refine
from mvdepth_cli.metrics import depth_metrics
from mvdepth_cli.predictor import Predictor
from hybrid_selection import kind_generator, kind_sample  # the scripts' folder is on sys.path
from synthetic_accuracy import FIRST_SEED

RULE = Path(__file__).parent / "results" / "far_guard_rule.json"
KEYS = ("l1_rel", "l1_inv", "sc_inv", "cp")


def score(kinds: list[str], candidates: list[float], n: int, check: int,
          weights: Path | None = None) -> dict[str, dict[str, dict[str, float]]]:
    """{kind: {"shipped" (no far guard) | "network" | "far=B": mean metrics}} over n scenes a kind."""
    shipped = Predictor(method="hybrid", weights=weights, hybrid_far_band=0)
    checked = {b: Predictor(method="hybrid", weights=weights, hybrid_far_band=b) for b in candidates}
    out = {}
    for kind in kinds:
        gen = kind_generator(kind)
        rows: dict[str, list] = {"shipped": [], "network": [], **{f"far={b:g}": [] for b in candidates}}
        for i in tqdm(range(n), desc=kind, unit="scene"):
            s, meas_T = kind_sample(kind, gen, FIRST_SEED + i)
            args = (s.ref_rgb, s.meas_rgbs, s.K, s.world_T_ref, meas_T)
            hybrid = shipped.predict(*args)
            ref_norm, cost = shipped.cost_volume(*args)
            prior = cv2.resize(np.asarray(shipped.infer(ref_norm, cost), np.float32), hybrid.shape[::-1],
                               interpolation=cv2.INTER_LINEAR)
            rows["shipped"].append(depth_metrics(1.0 / hybrid, s.depth_m))
            rows["network"].append(depth_metrics(1.0 / prior, s.depth_m))
            for b in candidates:
                guarded = refine.far_guarded(hybrid, prior, b)
                if i < check:  # the shortcut is the method itself
                    np.testing.assert_allclose(guarded, checked[b].predict(*args), rtol=1e-6, atol=1e-7)
                rows[f"far={b:g}"].append(depth_metrics(1.0 / guarded, s.depth_m))
        out[kind] = {name: {k: float(np.mean([r[k] for r in rs])) for k in KEYS} for name, rs in rows.items()}
    return out


def decide(table: dict, rule: dict) -> tuple[dict[str, dict], float | None]:
    """Per candidate whether it passes the rule (and why not), and the chosen far_band (None: none)."""
    verdicts = {}
    base = {k: table[k]["shipped"] for k in table}
    gloss = rule["gloss_kinds"]
    all_kinds = rule["kinds_of_the_rule"] + gloss
    for b in rule["candidates"]:
        name = f"far={b:g}"
        fails = []
        for k in rule["kinds_of_the_rule"]:
            c, s = table[k][name], base[k]
            for m in ("l1_rel", "l1_inv"):
                if c[m] > 1.01 * s[m]:
                    fails.append(f"{k} {m} {100 * (c[m] / s[m] - 1):+.2f} %")
            if c["cp"] < s["cp"] - 0.5:
                fails.append(f"{k} C.P. {c['cp'] - s['cp']:+.2f}")
        g_rel = float(np.mean([table[k][name]["l1_rel"] for k in gloss]))
        g_rel0 = float(np.mean([base[k]["l1_rel"] for k in gloss]))
        g_cp = float(np.mean([table[k][name]["cp"] for k in gloss]))
        g_cp0 = float(np.mean([base[k]["cp"] for k in gloss]))
        if g_rel > 0.95 * g_rel0:
            fails.append(f"gloss mean L1-rel {100 * (g_rel / g_rel0 - 1):+.2f} % (needs <= -5 %)")
        if g_cp < g_cp0:
            fails.append(f"gloss mean C.P. {g_cp - g_cp0:+.2f}")
        verdicts[name] = {"passes": not fails, "fails": fails,
                          "mean_cp": float(np.mean([table[k][name]["cp"] for k in all_kinds])),
                          "gloss_mean_l1_rel": g_rel, "gloss_mean_cp": g_cp}
    verdicts["shipped"] = {"mean_cp": float(np.mean([base[k]["cp"] for k in all_kinds])),
                           "gloss_mean_l1_rel": float(np.mean([base[k]["l1_rel"] for k in gloss])),
                           "gloss_mean_cp": float(np.mean([base[k]["cp"] for k in gloss]))}
    passing = [b for b in rule["candidates"] if verdicts[f"far={b:g}"]["passes"]]
    if not passing:
        return verdicts, None
    best = max(verdicts[f"far={b:g}"]["mean_cp"] for b in passing)
    return verdicts, max(b for b in passing if verdicts[f"far={b:g}"]["mean_cp"] >= best - 0.05)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=60)
    parser.add_argument("--check", type=int, default=2, help="scenes a kind checked against the method itself")
    parser.add_argument("--weights", type=Path, default=None, help="the hybrid's weights (default: the shipped ones)")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rule = json.loads(RULE.read_text())
    kinds = rule["kinds_of_the_rule"] + rule["gloss_kinds"]
    t0 = time.perf_counter()
    table = score(kinds, rule["candidates"], args.scenes, args.check, args.weights)
    verdicts, chosen = decide(table, rule)
    names = list(table[kinds[0]])
    print(f"{'':10s} " + " ".join(f"{k[:16]:>22s}" for k in kinds))
    for name in names:
        print(f"{name:10s} " + " ".join(f"{table[k][name]['l1_rel']:6.4f} {table[k][name]['l1_inv']:6.4f} "
                                        f"{table[k][name]['cp']:6.2f}" for k in kinds))
    for name, v in verdicts.items():
        print(f"{name:10s} mean C.P. {v['mean_cp']:.2f}, gloss L1-rel {v['gloss_mean_l1_rel']:.4f}, gloss C.P. "
              f"{v['gloss_mean_cp']:.2f}" + ("" if "passes" not in v else
                                           ("  passes" if v["passes"] else "  fails: " + "; ".join(v["fails"]))))
    print(f"chosen far_band: {chosen}   ({args.scenes} scenes a kind, seeds {FIRST_SEED} on, "
          f"{time.perf_counter() - t0:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps({"rule": str(RULE.name), "scenes": args.scenes, "first_seed": FIRST_SEED,
                                         "table": table, "verdicts": verdicts, "chosen_far_band": chosen}, indent=1))


if __name__ == "__main__":
    main()
