"""The ``ppl-ood`` command.

Each area registers its own sub-commands (``ppl_ood.cli.data`` for the simulator and datasets,
``ppl_ood.cli.models`` for training and prediction, ``ppl_ood.cli.experiment`` for ``reproduce``);
this module only builds the parser, imports the ``--plugin`` modules (any command, any position) and
turns expected errors into a one-line message and exit status 2. Heavy imports (torch, pyro,
pybullet) happen inside the handlers, so ``ppl-ood --help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from ppl_ood import __version__
from ppl_ood.cli import data as cli_data
from ppl_ood.cli import drive as cli_drive
from ppl_ood.cli import experiment as cli_experiment
from ppl_ood.cli import models as cli_models
from ppl_ood.cli.common import add_plugin_option, plugins_of
from ppl_ood.lock import OutputLocked
from ppl_ood.registry import PluginError, load_plugins


class UserError(Exception):
    """An error in what the user asked for; printed without a traceback."""


def _option_of(path: str, args: argparse.Namespace) -> str | None:
    """The option whose path is ``path``, lies below it or above it (``--out`` first)."""
    from pathlib import Path

    try:
        target = Path(path).resolve()
    except (OSError, RuntimeError, ValueError):
        return None
    names = sorted(vars(args), key=lambda k: k != "out")
    for name in names:
        values = getattr(args, name)
        for value in values if isinstance(values, list) else [values]:
            if isinstance(value, (str, Path)) and name not in ("command", "handler"):
                try:
                    mine = Path(value).resolve()
                except (OSError, RuntimeError, ValueError):
                    continue
                if mine == target or mine in target.parents or target in mine.parents:
                    return "--" + name.replace("_", "-")
    return None


def _describe(err: BaseException, args: argparse.Namespace) -> str:
    """The message of an expected error; a bare OS error gets its option and a fix."""
    if isinstance(err, OSError) and err.errno is not None and err.filename is not None:
        import errno
        from pathlib import Path

        option = _option_of(str(err.filename), args)
        what = f"{option}: " if option else ""
        fix = f"choose another {option}" if option else "check the path"
        if err.errno in (errno.EEXIST, errno.ENOTDIR) and Path(err.filename).is_file():
            return f"{what}{err.filename} is a file, where a folder must be; {fix}"
        return f"{what}{err.filename}: {err.strerror or type(err).__name__}; {fix}"
    return str(err)


def build_parser() -> argparse.ArgumentParser:
    """Return the parser with every sub-command registered."""
    parser = argparse.ArgumentParser(
        prog="ppl-ood",
        description="Task-aware generative uncertainty for out-of-distribution inputs "
        "(McAllister et al., ICRA 2019).",
    )
    parser.add_argument("--version", action="version", version=f"ppl-ood {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    cli_data.register(sub)
    cli_models.register(sub)
    cli_experiment.register(sub)
    cli_drive.register(sub)
    add_plugin_option(parser, top=True)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        load_plugins(plugins_of(argv))
    except PluginError as err:
        print(f"ppl-ood: error: {err}", file=sys.stderr)
        return 2
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.handler(args)
    except KeyboardInterrupt:
        how = "the same command" if args.command == "reproduce" else "with --resume"
        print(f"ppl-ood: interrupted; finished work is kept (rerun {how})", file=sys.stderr)
        return 130
    except (UserError, ValueError, OSError, OutputLocked) as err:
        print(f"ppl-ood {args.command}: error: {_describe(err, args)}", file=sys.stderr)
        return 2
    return int(result or 0)

