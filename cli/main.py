"""The `njf` command: a root group, error handling, and the dataset commands.

Commands are thin: parse, call one library function, report. A problem with the user's
input (:class:`~njf_data.errors.NjfError`) prints one line and exits 1; usage errors
exit 2; anything else is a bug in njf and says so (``--debug`` shows the traceback).
"""

from __future__ import annotations

import sys
import traceback

import click

from njf_cli import calibrate_commands, capture_commands, dataset_commands, shard_commands, train_commands
from njf_cli import control_commands, eval_commands, export_commands, motion_commands
from njf_cli import demo_commands
from njf_cli.common import AppContext
from njf_data import __version__
from njf_data.errors import NjfError
from njf_model.allocator import keep_freed_memory

CONTEXT_SETTINGS = {"help_option_names": ["-h", "--help"], "show_default": True, "max_content_width": 100}


@click.group(context_settings=CONTEXT_SETTINGS)
@click.version_option(__version__, "--version", prog_name="njf")
@click.option("--debug", is_flag=True, help="Show the full traceback when something fails.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """njf: Neural Jacobian Fields, from multi-view RGB-D video of a robot to single-camera control.

    Every command works on a dataset directory (see docs/format.md); run the stages in
    order and check where a dataset stands with `njf status DATASET`.
    """
    ctx.ensure_object(AppContext).debug = debug


dataset_commands.register(cli)
capture_commands.register(cli)
calibrate_commands.register(cli)
motion_commands.register(cli)
shard_commands.register(cli)
train_commands.register(cli)
eval_commands.register(cli)
control_commands.register(cli)
export_commands.register(cli)
demo_commands.register(cli)


def main(argv: list[str] | None = None) -> None:
    """Console entry point: run the CLI and turn failures into one line and an exit code."""
    args = sys.argv[1:] if argv is None else argv
    debug = "--debug" in args
    keep_freed_memory()  # torch's batches reuse freed memory instead of faulting in fresh pages
    try:
        code = cli.main(args=args, prog_name="njf", standalone_mode=False, obj=AppContext(argv=tuple(args)))
    except click.exceptions.Abort:
        click.echo("njf: aborted", err=True)
        sys.exit(130)
    except click.ClickException as e:
        e.show()
        sys.exit(e.exit_code)
    except NjfError as e:
        if debug:
            traceback.print_exc()
        click.echo(f"error: {e}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        click.echo("njf: interrupted; committed work is kept, rerun the same command to resume", err=True)
        sys.exit(130)
    except Exception as e:  # noqa: BLE001 - the last line of defence: never a bare traceback
        if debug:
            traceback.print_exc()
        click.echo(f"internal error: {type(e).__name__}: {e} (a bug in njf; rerun with --debug for the "
                   "traceback and report it)", err=True)
        sys.exit(1)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
