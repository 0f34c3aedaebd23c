"""What a many-sequence run reports (`sequences.run_sequences`): OUT/summary.json (every sequence's
status, counts and mean metrics, and the means over sequences and over frames: it depends only on
the inputs and settings, not on how many ranks ran it) and OUT/sequences.csv (the same, one row per
sequence, with each one's frames per second), merged from the sequences' own files on disk; and
whether a sequence's folder holds a finished run of these settings, model and inputs."""
from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .atomic import write_text
from .metrics import FRAME_KEYS, SUMMARY_KEYS
from .sequence_plan import FRAMES_CSV, RUN_STATE, SUMMARY_JSON, TIMING_JSON
from .sequence_report import dump_json, mean_of_rows

SEQUENCES_CSV = "sequences.csv"
MEAN_KEYS = tuple(k for k in SUMMARY_KEYS if k not in ("n_frames", "n_pixels"))
CSV_COLUMNS = ("name", "folder", "status", "note", "layout", "frames", "processed", "skipped", "measurement_frames",
               "with_ground_truth", *SUMMARY_KEYS, "frames_per_second")


@dataclass(frozen=True)
class Entry:
    """A folder of a many-sequence run: its output name, the folder as given or found, and either
    the reason it is skipped (not a sequence) or its layout, posed frames and inputs digest."""

    name: str
    folder: str
    reason: str | None = None
    layout: str | None = None
    frames: int = 0
    inputs: str | None = None


def _read_json(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def sequence_done(seq_out: Path, entry: Entry, settings: dict, model: dict) -> bool:
    """True when `seq_out` holds a finished run of this entry with these settings and model: its
    frames.csv, summary.json and timing.json, a summary of the same settings and model written after
    the folder's resume record, and that record of the same inputs."""
    paths = [seq_out / n for n in (FRAMES_CSV, SUMMARY_JSON, TIMING_JSON, RUN_STATE)]
    if not all(p.is_file() for p in paths):
        return False
    summary, record = _read_json(seq_out / SUMMARY_JSON), _read_json(seq_out / RUN_STATE)
    if summary is None or record is None or record.get("inputs") != entry.inputs:
        return False
    if summary.get("settings") != json.loads(dump_json(settings)) or summary.get("model") != json.loads(dump_json(model)):
        return False
    try:  # a rerun with other settings or inputs rewrites the record first: the summary is then older
        return (seq_out / SUMMARY_JSON).stat().st_mtime_ns >= (seq_out / RUN_STATE).stat().st_mtime_ns
    except OSError:
        return False


def _frame_rows(path: Path) -> list[list[float]]:
    """frames.csv's metric columns (`FRAME_KEYS`) of its scored frames."""
    rows = []
    with open(path, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            if row.get("status") == "done" and row.get("density"):
                rows.append([float(row[k]) if row.get(k) else math.nan for k in FRAME_KEYS])
    return rows


def _row(out: Path, entry: Entry, failed: dict[str, str]) -> tuple[dict, float | None, list[list[float]]]:
    """An entry's summary row, its frames per second and its scored frames' metric rows."""
    row: dict = {"name": entry.name, "folder": entry.folder, "layout": entry.layout, "frames": entry.frames}
    if entry.reason is not None:
        return {**row, "status": "skipped", "note": entry.reason}, None, []
    if entry.name in failed:
        return {**row, "status": "failed", "note": failed[entry.name]}, None, []
    seq_out = out / entry.name
    summary = _read_json(seq_out / SUMMARY_JSON) or {}
    timing = _read_json(seq_out / TIMING_JSON) or {}
    counts = summary.get("counts", {})
    row.update(status="done", note="", layout=summary.get("layout", entry.layout), frames=counts.get("frames"),
               processed=counts.get("processed"), skipped=len(summary.get("skipped", [])),
               measurement_frames=counts.get("measurement_frames"), with_ground_truth=counts.get("with_ground_truth"),
               metrics=summary.get("metrics"))
    return row, timing.get("frames_per_second"), _frame_rows(seq_out / FRAMES_CSV)


def _mean_over_sequences(rows: list[dict]) -> dict | None:
    """Each metric's mean over the sequences that have it (sequences, frames and pixels summed)."""
    scored = [r["metrics"] for r in rows if r.get("metrics")]
    if not scored:
        return None
    out: dict = {}
    for key in MEAN_KEYS:
        values = [m[key] for m in scored if isinstance(m.get(key), (int, float)) and math.isfinite(m[key])]
        out[key] = float(np.mean(values)) if values else math.nan
    out.update(n_sequences=len(scored), n_frames=sum(int(m.get("n_frames") or 0) for m in scored),
               n_pixels=sum(int(m.get("n_pixels") or 0) for m in scored))
    return out


def _fmt(value: object) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def merge_summary(out: Path, entries: list[Entry], settings: dict, model: dict, failed: dict[str, str]) -> dict:
    """Write OUT/summary.json and OUT/sequences.csv from the sequences' files -> the summary."""
    rows, fps, frame_rows = [], [], []
    for entry in entries:
        row, rate, scored = _row(out, entry, failed)
        rows.append(row)
        fps.append(rate)
        frame_rows += scored
    done = [r for r in rows if r["status"] == "done"]
    summary = {
        "counts": {"sequences": sum(r["status"] != "skipped" for r in rows), "done": len(done),
                   "failed": sum(r["status"] == "failed" for r in rows),
                   "skipped": sum(r["status"] == "skipped" for r in rows),
                   "frames": sum(r["frames"] or 0 for r in done), "processed": sum(r["processed"] or 0 for r in done),
                   "skipped_frames": sum(r["skipped"] for r in done),
                   "with_ground_truth": sum(r["with_ground_truth"] or 0 for r in done)},
        "sequences": rows,
        "skipped": [{"folder": r["folder"], "reason": r["note"]} for r in rows if r["status"] == "skipped"],
        "failed": [{"name": r["name"], "reason": r["note"]} for r in rows if r["status"] == "failed"],
        "settings": settings, "model": model,
        "mean_over_sequences": _mean_over_sequences(done),
        "mean_over_frames": mean_of_rows(np.array(frame_rows)) if frame_rows else None,
    }
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for row, rate in zip(rows, fps):
        metrics = row.get("metrics") or {}
        writer.writerow([_fmt(row.get(k)) for k in CSV_COLUMNS[:10]] + [_fmt(metrics.get(k)) for k in SUMMARY_KEYS]
                        + [_fmt(rate)])
    write_text(out / SEQUENCES_CSV, text.getvalue())
    write_text(out / SUMMARY_JSON, dump_json(summary))
    return summary
