"""TUM RGB-D text files: image lists (`rgb.txt`, `depth.txt`), trajectories, timestamp association."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import file_error
from .poses import MAX_DT_S, quat_pose, read_pose_rows
from .text import check_sorted, number, read_rows, show


def read_tum_list(path: str | Path, check_files: bool = False) -> list[tuple[float, str]]:
    """(timestamp s, file name) of each line of a TUM `rgb.txt`/`depth.txt`, sorted, no repeats.

    check_files: every file (relative to the list's folder) must exist.
    """
    entries: list[tuple[float, str]] = []
    lines: list[int] = []
    for line, fields in read_rows(path, numbers=False):
        if len(fields) != 2:
            raise file_error(path, f"has {len(fields)} fields; a list line needs 2 (timestamp filename)", line)
        t = number(fields[0], path, line)
        if check_files:
            try:
                exists = (Path(path).parent / fields[1]).is_file()
            except (OSError, ValueError):
                exists = False
            if not exists:
                raise file_error(path, f"refers to {show(fields[1])}, which does not exist", line)
        entries.append((t, fields[1]))
        lines.append(line)
    if not entries:
        raise file_error(path, "has no entries (only comments or blank lines)")
    check_sorted(np.asarray([t for t, _ in entries]), lines, path)
    return entries


def read_trajectory(path: str | Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """TUM trajectory `timestamp tx ty tz qx qy qz qw` -> (timestamps (N,) s, N camera-to-world 4x4)."""
    lines, table = read_pose_rows(path, (8,), "8 (timestamp tx ty tz qx qy qz qw)")
    poses = [quat_pose(v[1:], path, line) for line, v in zip(lines, table)]
    check_sorted(table[:, 0], lines, path)
    return table[:, 0].copy(), poses


def associate(ts_a: Sequence[float] | np.ndarray, ts_b: Sequence[float] | np.ndarray,
              max_dt: float = MAX_DT_S) -> list[tuple[int, int]]:
    """One-to-one nearest-timestamp matches (i, j), |a_i - b_j| < max_dt, sorted by i.

    As TUM's associate.py: all candidate pairs are taken greedily by smallest difference, each
    timestamp used at most once.
    """
    a = np.asarray(ts_a, dtype=np.float64).reshape(-1)
    b = np.asarray(ts_b, dtype=np.float64).reshape(-1)
    order_b = np.argsort(b, kind="stable")
    b_sorted = b[order_b]
    lo = np.searchsorted(b_sorted, a - max_dt, side="left")
    hi = np.searchsorted(b_sorted, a + max_dt, side="right")
    candidates = []
    for i in range(len(a)):
        for k in range(int(lo[i]), int(hi[i])):
            diff = abs(a[i] - b_sorted[k])
            if diff < max_dt:
                candidates.append((diff, i, int(order_b[k])))
    candidates.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    matches = []
    for _, i, j in candidates:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            matches.append((i, j))
    return sorted(matches)
