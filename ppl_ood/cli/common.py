"""Options and checks that several sub-commands share.

``--scenarios-dir``, ``--plugin``, ``--precision``, ``--device``, ``--backend`` and
``--ray-address``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from ppl_ood.inference.precision import Precision

PLUGIN_HELP = (
    "import MODULE first, so that the families, encoders, likelihoods and rules it registers "
    "can be named (repeatable; a module file in the current folder or on PYTHONPATH)"
)


PRECISIONS = tuple(p.value for p in Precision)
"""The values of ``--precision`` (:class:`ppl_ood.inference.precision.Precision`)."""


def add_precision(p: argparse.ArgumentParser, default: str | None = "fp32") -> None:
    """Add ``--precision fp32|bf16|auto`` to ``p`` (``default`` None: the experiment file's)."""
    said = "the experiment's, fp32 unless it says" if default is None else default
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=default,
        help=f"arithmetic of the network passes: fp32, bf16 autocast (faster on CPUs with "
        f"AMX/AVX512-BF16 and on GPUs, emulated and slower elsewhere), or auto (bf16 "
        f"prediction only where the hardware has native bf16, fp32 training; default {said})",
    )


def add_scenarios_dir(p: argparse.ArgumentParser) -> None:
    """Add ``--scenarios-dir DIR`` (repeatable) to ``p``."""
    p.add_argument(
        "--scenarios-dir",
        type=Path,
        action="append",
        default=None,
        metavar="DIR",
        help="extra folder of scenario *.toml files (repeatable; also $PPL_OOD_SCENARIOS)",
    )


def extra_dirs(args: argparse.Namespace) -> list[Path] | None:
    """The ``--scenarios-dir`` folders, each checked to be a folder."""
    dirs = args.scenarios_dir
    for d in dirs or []:
        if not d.is_dir():
            raise FileNotFoundError(
                f"--scenarios-dir: {d} is not a folder; pass a folder of scenario *.toml files"
            )
    return dirs


def add_plugin_option(parser: argparse.ArgumentParser, top: bool = False) -> None:
    """Add ``--plugin MODULE`` to ``parser`` and to every sub-command below it.

    The modules are imported by :func:`plugins_of` before the command line is parsed, so the
    option can stand anywhere; on the sub-commands it only documents itself.
    """
    parser.add_argument(
        "--plugin",
        action="append",
        metavar="MODULE",
        default=[] if top else argparse.SUPPRESS,
        help=PLUGIN_HELP,
    )
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                add_plugin_option(sub)


def plugins_of(argv: Sequence[str]) -> list[str]:
    """The ``--plugin`` modules named anywhere in ``argv``."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--plugin", action="append", default=[])
    known, _ = pre.parse_known_args(list(argv))
    return known.plugin


def positive(value: int | None, arg: str) -> None:
    """:func:`ppl_ood.data.checks.check_positive` for an option that may be left out (None)."""
    from ppl_ood.data.checks import check_positive

    if value is not None:
        check_positive(value, arg)


def number_in(low: float, high: float, low_open: bool = True, high_open: bool = False):
    """An argparse ``type``: a finite float in the interval from ``low`` to ``high``.

    ``low_open`` / ``high_open`` leave that end out, e.g. ``number_in(0, 1)`` is ``(0, 1]``.
    A value outside (NaN and infinities included) is refused when the command line is parsed,
    before any work, with ``argument --opt: must be a finite number in (0, 1], got '1e30'``.
    """
    import math

    span = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        below = value <= low if low_open else value < low
        above = value >= high if high_open else value > high
        if not math.isfinite(value) or below or above:
            raise argparse.ArgumentTypeError(f"must be a finite number in {span}, got {text!r}")
        return value

    parse.__name__ = f"number in {span}"
    return parse


def file_out(text: str) -> Path:
    """An argparse ``type`` for an output that is one file: refuses a name that ends in ``/``.

    ``newdir/`` names a folder (``Path`` would drop the slash and write a file ``newdir``); an
    existing folder is refused by the command's own output check.
    """
    import os

    if text.endswith(("/", os.sep)) or text in ("", ".", ".."):
        raise argparse.ArgumentTypeError(
            f"{text!r} names a folder; this output is one file: give a file name (e.g. "
            f"{text.rstrip('/' + os.sep) or '.'}/predictions.json)"
        )
    return Path(text)


def add_engine(p: argparse.ArgumentParser, default: str | None = "local") -> None:
    """Add ``--backend local|ray`` and ``--ray-address ADDR`` to ``p``."""
    from ppl_ood.parallel import BACKENDS

    said = "the experiment's, local unless it says" if default is None else default
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default=default,
        help=f"where the tasks run: local worker processes, or a Ray cluster (pip install "
        f"'ppl-ood[ray]'); default {said}",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDR",
        help="with --backend ray: the cluster's HOST:PORT (from `ray start --head`), or auto; "
        "default: start a local Ray",
    )


def engine_of(args: argparse.Namespace) -> tuple[str, str | None]:
    """``(backend, address)`` of the command line; ``--ray-address`` needs ``--backend ray``."""
    if args.ray_address is not None and args.backend != "ray":
        raise ValueError("--ray-address: only with --backend ray")
    return args.backend, args.ray_address


def add_device(p: argparse.ArgumentParser, default: str | None = "cpu") -> None:
    """Add ``--device cpu|cuda|auto`` to ``p`` (``default`` None: the experiment file's)."""
    said = "the experiment's, cpu unless it says" if default is None else default
    p.add_argument(
        "--device",
        default=default,
        metavar="DEVICE",
        help=f"where the networks run: cpu, cuda (cuda:K, K a GPU index) or auto (cuda if "
        f"available); checked before any work; default {said}",
    )


def check_device(name: str | None, backend: str | None = "local") -> None:
    """Refuse a ``--device`` that is not one, or (run here) not available here, before any work.

    With ``--backend ray`` only the name is checked: the GPUs are the cluster's.
    """
    from ppl_ood.inference.device import check_device_name, resolve_device

    if name is None:
        return
    if backend == "ray":
        check_device_name(name, "--device")
    else:
        resolve_device(name, "--device")
