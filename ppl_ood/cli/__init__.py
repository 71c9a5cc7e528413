"""The ``ppl-ood`` command.

Each area registers its own sub-commands (``ppl_ood.cli.data`` for the simulator and datasets,
``ppl_ood.cli.models`` for training and prediction, ``ppl_ood.cli.experiment`` for ``reproduce``);
this module only builds the parser, imports the ``--plugin`` modules (any command, any position) and
turns expected errors into a one-line message and exit status 2. The parser (:class:`Parser`, also
every sub-command's) refuses a single-valued option given twice and prints its own errors (a
missing option, a bad value) as one line too. Heavy imports (torch, pyro,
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


class _Once:
    """An argparse action given at most once on a command line (mixed into the store actions).

    ``--env a --env b`` is refused (``argument --env: given more than once``) instead of keeping
    ``b`` silently; the options meant to repeat (``action="append"``: ``--plugin``, ``--option``,
    ``--encoder-option``, ``--scenarios-dir``, ``drive --env``, ...) are untouched.
    """

    def __call__(self, parser, namespace, values, option_string=None):  # noqa: D102
        if option_string is not None:
            given = parser.__dict__.setdefault("_given", set())
            if id(self) in given:
                takes = " (with all its values after it)" if self.nargs in ("+", "*") else ""
                raise argparse.ArgumentError(
                    self, f"given more than once; give it once{takes}"
                )
            given.add(id(self))
        super().__call__(parser, namespace, values, option_string)


class Parser(argparse.ArgumentParser):
    """The parser of ``ppl-ood`` and of every sub-command: a single-valued option is given once.

    Every action that stores one value (``store``, ``store_const``, ``store_true``,
    ``store_false``) refuses to be given a second time; sub-parsers are of this class too
    (argparse makes them of the parent's class), so the rule holds for every sub-command,
    whichever module registers it.
    """

    def __init__(self, *args, **kwargs) -> None:  # noqa: D107
        super().__init__(*args, **kwargs)
        for name, base in ((None, argparse._StoreAction), ("store", argparse._StoreAction),
                           ("store_const", argparse._StoreConstAction),
                           ("store_true", argparse._StoreTrueAction),
                           ("store_false", argparse._StoreFalseAction)):  # fmt: skip
            self.register("action", name, type(f"Once{base.__name__}", (_Once, base), {}))

    def parse_known_args(self, args=None, namespace=None):  # noqa: D102
        self._given = set()  # the options seen in this parse
        return super().parse_known_args(args, namespace)

    def error(self, message: str):
        """Print one line, ``PROG: error: MESSAGE (see PROG --help)``, and exit with status 2."""
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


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
    parser = Parser(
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
    except (UserError, ValueError, OSError, OutputLocked, FloatingPointError) as err:
        print(f"ppl-ood {args.command}: error: {_describe(err, args)}", file=sys.stderr)
        return 2
    return int(result or 0)

