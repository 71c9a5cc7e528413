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
from ppl_ood.cli import experiment as cli_experiment
from ppl_ood.cli import models as cli_models
from ppl_ood.cli.common import add_plugin_option, plugins_of
from ppl_ood.registry import PluginError, load_plugins


class UserError(Exception):
    """An error in what the user asked for; printed without a traceback."""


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
    except (UserError, ValueError, FileNotFoundError, PermissionError, OSError) as err:
        print(f"ppl-ood {args.command}: error: {err}", file=sys.stderr)
        return 2
    return int(result or 0)

