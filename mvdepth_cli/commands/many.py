"""`mvdepth sequence FOLDER FOLDER ... --out DIR` (or `--recursive`): the many-sequence run of
`mvdepth_cli.sequences.run_sequences`, and what the terminal says of it."""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import click

from ..errors import MvdepthError
from ..sequences import SEQUENCES_CSV, SUMMARY_JSON, run_sequences

_SHOWN = (("l1_rel", "L1-rel", ".4f"), ("l1_inv", "L1-inv", ".4f"), ("sc_inv", "sc-inv", ".4f"),
          ("cp", "C.P. %", ".2f"), ("rmse", "RMSE m", ".4f"), ("delta1", "delta<1.25", ".4f"))


def _metrics_line(label: str, m: dict | None) -> str | None:
    if not m:
        return None
    shown = "  ".join(f"{name} {m[key]:{spec}}" for key, name, spec in _SHOWN
                      if isinstance(m.get(key), (int, float)) and m[key] == m[key])
    return f"{label}: {shown}"


def run_many(folders: tuple[Path, ...], recursive: bool, say: Callable[[str], None], out_dir: Path,
             **settings: object) -> None:
    """Run the sequences, print the counts and means; a failed sequence makes the exit code 1
    (after the summary is written, which lists it)."""
    result = run_sequences(folders, out_dir, recursive=recursive, log=say, **settings)
    if not result.merged:
        by = "rank 0 wrote the summary" if result.launch.group else "the last rank to finish writes the summary"
        click.echo(f"rank {result.launch.rank}: finished its {len(result.mine)} sequences; {by}")
        if mine_failed := [name for name in result.mine if name in result.failed]:
            raise MvdepthError(f"rank {result.launch.rank}: {len(mine_failed)} sequences not finished: "
                               f"{', '.join(mine_failed[:3])}{', ...' if len(mine_failed) > 3 else ''}; "
                               "rerun the same command to finish them")
        return
    counts, summary = result.summary["counts"], result.summary
    click.echo(f"{counts['sequences']} sequences: {counts['done']} done, {counts['failed']} not finished, "
               f"{counts['skipped']} folders skipped (not a sequence); {counts['processed']} of {counts['frames']} "
               f"frames processed")
    for item in summary["skipped"]:
        click.echo(f"skipped {item['folder']}: {item['reason']}")
    for line in (_metrics_line("mean over sequences", summary["mean_over_sequences"]),
                 _metrics_line("mean over frames", summary["mean_over_frames"])):
        if line:
            click.echo(line)
    click.echo(f"wrote {Path(out_dir) / SUMMARY_JSON} and {Path(out_dir) / SEQUENCES_CSV}")
    if result.failed:
        names = ", ".join(f"{k} ({v})" for k, v in list(result.failed.items())[:3])
        raise MvdepthError(f"{len(result.failed)} sequences not finished: {names}"
                           f"{', ...' if len(result.failed) > 3 else ''}; rerun the same command to finish them")
