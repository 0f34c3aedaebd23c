"""The `mvdepth` command group. Each subcommand lives in `mvdepth_cli/commands/` and only parses,
calls the library and reports; a `MvdepthError` becomes one line on stderr and exit code 1."""
from __future__ import annotations

import warnings

import click

from . import __version__, native
from .errors import MvdepthError
from .hardware import cpu_bf16


class _Group(click.Group):
    """Turns the tool's own errors (and OS and out-of-memory errors) into one line and exit code 1,
    unless --debug."""

    def invoke(self, ctx: click.Context):  # type: ignore[override]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("always", UserWarning)
                warnings.showwarning = _show_warning
                return super().invoke(ctx)
        except MvdepthError as e:
            if (ctx.obj or {}).get("debug"):
                raise
            raise click.ClickException(str(e)) from None
        except OSError as e:
            if (ctx.obj or {}).get("debug"):
                raise
            where = f"{e.filename}: " if getattr(e, "filename", None) else ""
            raise click.ClickException(f"{where}{e.strerror or e}") from None
        except MemoryError:
            if (ctx.obj or {}).get("debug"):
                raise
            raise click.ClickException("out of memory: an input may be too large for this machine "
                                       "(--debug shows where)") from None


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
    """Warnings become one line on stderr (no source location: they speak of the user's files)."""
    click.echo(f"Warning: {message}", err=True)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="mvdepth",
                      message=f"%(prog)s %(version)s (compiled kernels: {native.status()}; "
                              f"bf16 on this CPU: {'native' if cpu_bf16()[0] else 'emulated'}: {cpu_bf16()[1]})")
@click.option("--debug", is_flag=True, help="Show the full Python traceback on errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """Dense metric depth from posed images (MVDepthNet, Wang & Shen 3DV 2018)."""
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug


def _register() -> None:
    from .commands import COMMANDS

    for command in COMMANDS:
        cli.add_command(command)


_register()


def main() -> None:
    """Console entry point (`mvdepth`)."""
    cli(prog_name="mvdepth")
