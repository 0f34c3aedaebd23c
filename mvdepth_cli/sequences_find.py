"""Which folders a many-sequence run (`sequences.run_sequences`) takes, under which output names,
and each rank's share of them: pure but for reading the folders (their layout, frames and inputs)."""
from __future__ import annotations

import warnings
from collections.abc import Iterable
from pathlib import Path

from .datasets import READERS, detect_format, open_sequence
from .errors import MvdepthError
from .geometry import to_opencv_c2w
from .sequence_plan import SUMMARY_JSON, SequenceConfig
from .sequence_resume import inputs_digest
from .sequences_report import SEQUENCES_CSV, Entry

RESERVED = {SUMMARY_JSON, SEQUENCES_CSV}  # OUT's own files: no sequence folder takes their names


def _candidates(folders: Iterable[Path], recursive: bool, layout: str, out: Path) -> list[tuple[Path, str | None]]:
    """The folders to run, in order, as (folder, None), and those that are not a sequence as (folder,
    why). recursive: each folder that is not a sequence is searched below (hidden folders and `out`
    left out); one with no sequence anywhere below it is listed once, as not a sequence."""
    def is_sequence(d: Path) -> str | None:
        if layout != "auto":
            return None if READERS[layout].detect(d) else f"not a {layout} folder"
        try:
            detect_format(d)
        except MvdepthError as e:
            return str(e).removeprefix(f"{d}: ")
        return None

    seen: set[Path] = {out}  # folders searched (a link back up is not followed again), and the output

    def walk(d: Path) -> list[tuple[Path, str | None]]:
        if (why := is_sequence(d)) is None:
            return [(d, None)]
        try:
            subs = sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith(".")
                          and p.resolve() not in seen)
        except OSError as e:
            return [(d, f"{why}; cannot list it: {e.strerror or e}")]
        seen.update(p.resolve() for p in subs)
        found = [walk(p) for p in subs]
        if not any(why_sub is None for items in found for _, why_sub in items):
            return [(d, f"{why}; no sequence below it either" if subs else why)]
        return [item for items in found for item in items]

    out_list: list[tuple[Path, str | None]] = []
    for folder in folders:
        folder = Path(folder)
        if not folder.is_dir():
            out_list.append((folder, "not a folder" if folder.exists() else "folder not found"))
        elif recursive:
            seen.add(folder.resolve())
            out_list += walk(folder)
        else:
            out_list.append((folder, is_sequence(folder)))
    return out_list


def unique_names(folders: list[Path]) -> list[str]:
    """Each folder's output name: its own name; where several share one, the first (in the order
    given: the command line, a recursive search in sorted order) keeps it and the next get `-2`,
    `-3`, ... (the smallest not taken by any folder's name or an earlier one)."""
    bases = [f.resolve().name if f.name in ("", ".", "..") else f.name for f in folders]
    taken = set(bases) | RESERVED
    used: set[str] = set(RESERVED)
    names = []
    for base in bases:
        name, k = base, 2
        while name in used:
            while (name := f"{base}-{k}") in taken or name in used:
                k += 1
        used.add(name)
        names.append(name)
    return names


def find_sequences(folders: Iterable[str | Path], config: SequenceConfig, recursive: bool = False,
                   out: Path | None = None) -> list[Entry]:
    """Every folder to run (sequences opened, frames counted, inputs digested) or to list as
    skipped (not a sequence, or its reader refused it: the one-line reason), in order."""
    found = _candidates([Path(f) for f in folders], recursive, config.format,
                        Path(out).resolve() if out is not None else Path("/nonexistent"))
    names = unique_names([f for f, _ in found])
    entries = []
    for (folder, why), name in zip(found, names):
        if why is not None:
            entries.append(Entry(name, str(folder), reason=why))
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the run itself says them
                seq = open_sequence(folder, config.format, config.intrinsics, images=config.images,
                                    scale=config.scale)
        except MvdepthError as e:
            entries.append(Entry(name, str(folder), reason=str(e).removeprefix(f"{folder}: ")))
            continue
        for f in seq.frames:  # as run_sequence holds them: the digest of its resume record
            f.world_T_cam = to_opencv_c2w(f.world_T_cam, config.pose_convention, config.pose_direction)
        entries.append(Entry(name, str(folder), layout=seq.format, frames=len(seq), inputs=inputs_digest(seq)))
    return entries


def shares(frames: list[int], world_size: int) -> list[list[int]]:
    """Indices of `frames` (per sequence) for each rank: the longest first to the least loaded rank
    (ties: the lower rank; equal lengths in the order given), each share then in the order given."""
    load = [0] * world_size
    out: list[list[int]] = [[] for _ in range(world_size)]
    for i in sorted(range(len(frames)), key=lambda i: (-frames[i], i)):
        rank = min(range(world_size), key=lambda r: (load[r], r))
        out[rank].append(i)
        load[rank] += max(frames[i], 1)
    return [sorted(s) for s in out]
