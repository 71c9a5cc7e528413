"""Figs. 4 and 6: crashes averted against autonomy, one line per method."""

from __future__ import annotations

import re
from collections.abc import Mapping
from enum import Enum

import numpy as np
from matplotlib.figure import Figure

from ppl_ood.config import choose
from ppl_ood.figures.common import (
    FAMILY_COLOURS,
    NLL_COLOUR,
    SPARE_COLOURS,
    check_finite,
    new_figure,
)


class CurveAxis(str, Enum):
    """What the horizontal axis of :func:`curves_figure` shows."""

    AUTONOMY = "autonomy"
    """Fraction of motions without intervention, 0 to 1 (the design; better is top right)."""

    INTERVENTION = "intervention"
    """Fraction of motions with intervention, 1 - autonomy (the paper's text; top left)."""

    FOOTNOTE = "footnote"
    """The paper's footnote reading: 1 - FP / (FP + TP), the share of interventions that were
    needed (:meth:`ppl_ood.evaluation.curves.Curve.footnote_autonomy`); top right is better."""


def _footnote_x(aut: np.ndarray, avt: np.ndarray, n: int, c: int) -> np.ndarray:
    inter = (1.0 - aut) * n  # TP + FP
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(inter > 0.5, avt * c / np.maximum(inter, 1e-12), 1.0)


_VAE_RE = re.compile(r"[\s+_\-]*\(?\bvae\b\)?", re.IGNORECASE)


def family_key(name: str) -> str:
    """The family a curve's name belongs to, without its VAE marker.

    ``"BBB + VAE"``, ``"bbb_vae"`` and ``"bbb"`` give ``"bbb"``; ``"Concrete Dropout"`` gives
    ``"concrete_dropout"``. Curves of one family share a colour.
    """
    s = _VAE_RE.sub("", name.replace("_", " ")).strip().lower()
    s = re.sub(r"\s*\+\s*", "+", s)
    return re.sub(r"[\s\-]+", "_", s)


def _has_vae(name: str) -> bool:
    return _VAE_RE.search(name.replace("_", " ")) is not None


def curves_figure(
    curves: Mapping[str, object],
    with_vae: Mapping[str, bool] | None = None,
    title: str = "",
    x_axis: CurveAxis | str = CurveAxis.AUTONOMY,
    band: tuple[float, float] | None = (0.5, 0.9),
) -> Figure:
    """Crashes averted against autonomy for every method (the paper's Figs. 4 and 6).

    Every family has its own colour, dashed without the VAE and solid with it; the NLL-only
    baseline (``curve.rule == "nll"`` or a name ``"nll"``) is grey; the random rule (averted =
    1 - autonomy) is a thin dotted diagonal; the autonomy levels of Table I are shaded. A
    curve's ``beta = 0`` point (``curve.neutral``: where the rule trusts the predicted mean
    alone; to its right the rule is reached with beta < 0, not risk-averse) is a dot.

    With ``x_axis="footnote"`` the horizontal axis is the paper's footnote reading of autonomy,
    TP / (TP + FP); the random rule is then the vertical line at the crash rate C / N.

    Args:
        curves: Method name -> :class:`ppl_ood.evaluation.curves.Curve` (anything with ``.autonomy``
            (K,), ``.averted`` (K,) and ``.rule``, or its ``to_dict()``).
        with_vae: Method name -> whether it uses the VAE; None to read it from the name
            (a ``vae`` token: ``"BBB + VAE"``, ``"bbb_vae"``).
        title: Axes title.
        x_axis: :class:`CurveAxis` (``"autonomy"``, ``"intervention"`` or ``"footnote"``).
        band: Autonomy range to shade (fractions), None for none.

    Returns:
        The figure (one axes).
    """
    axis = choose(CurveAxis, x_axis, "x_axis")
    if not isinstance(curves, Mapping) or not curves:
        raise ValueError("curves: pass a non-empty dict of method name -> Curve")
    if with_vae is not None:
        missing = sorted(set(curves) - set(with_vae))
        if missing:
            raise ValueError(f"with_vae: no entry for {missing}; give every curve's name or None")
    fig = new_figure(6.0, 4.6)
    ax = fig.add_subplot()
    flip = axis is CurveAxis.INTERVENTION
    foot = axis is CurveAxis.FOOTNOTE
    if foot:
        band = None  # Table I's levels are of the text's reading
    if band is not None:
        lo, hi = sorted(band)
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"band: {band} must be two fractions in [0, 1]")
        ax.axvspan(
            1 - hi if flip else lo,
            1 - lo if flip else hi,
            color="0.92",
            zorder=0,
            label=f"Table I: {100 * lo:g}-{100 * hi:g} % autonomy",
        )
    if not foot:
        ax.plot([0, 1], [1, 0] if not flip else [0, 1], ":", color="0.6", lw=0.8, label="random")
    neutral_label = "beta = 0 (right of it: beta < 0)" if not foot else "beta = 0"
    random_drawn = False
    spare = iter(SPARE_COLOURS * 4)
    colours: dict[str, str] = {}
    for name, cv in curves.items():
        d = cv if isinstance(cv, Mapping) else None
        try:
            aut = np.asarray(d["autonomy"] if d else cv.autonomy, dtype=np.float64)
            avt = np.asarray(d["averted"] if d else cv.averted, dtype=np.float64)
            rule = str(d.get("rule", "") if d else getattr(cv, "rule", ""))
            neutral = d.get("neutral") if d else getattr(cv, "neutral", None)
            nc = (
                (int(d["n_motions"]), int(d["n_crashes"]))
                if d
                else (int(cv.n_motions), int(cv.n_crashes))
            ) if foot else None
        except (AttributeError, KeyError, TypeError):
            raise ValueError(
                f"curves[{name!r}]: expected a Curve (with .autonomy, .averted, .rule) "
                f"or its to_dict(), got {type(cv).__name__}"
            ) from None
        if aut.ndim != 1 or aut.shape != avt.shape or aut.size < 1:
            raise ValueError(
                f"curves[{name!r}]: autonomy {aut.shape} and averted {avt.shape} must be "
                "equal-length 1-D arrays"
            )
        check_finite(np.r_[aut, avt], f"curves[{name!r}]")
        vae = _has_vae(name) if with_vae is None else bool(with_vae[name])
        fam = family_key(name)
        if rule == "nll" or fam == "nll":
            colour, style = NLL_COLOUR, "-"
        else:
            if fam not in colours:
                colours[fam] = FAMILY_COLOURS.get(fam) or next(spare)
            colour, style = colours[fam], "-" if vae else "--"
        if foot:
            x = _footnote_x(aut, avt, *nc)
            if not random_drawn:
                ax.axvline(nc[1] / nc[0], ls=":", color="0.6", lw=0.8, label="random (C / N)")
                random_drawn = True
        else:
            x = 1.0 - aut if flip else aut
        ax.plot(x, avt, style, color=colour, lw=1.8 if vae else 1.5, label=name)
        if neutral is not None:
            na, nv = (float(v) for v in neutral)
            nx = _footnote_x(np.array([na]), np.array([nv]), *nc)[0] if foot else (
                1.0 - na if flip else na
            )
            ax.plot([nx], [nv], "o", color=colour, mec="black", mew=0.6, ms=5, zorder=5,
                    label=neutral_label)  # fmt: skip
            neutral_label = None
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    if foot:
        ax.set_xlabel("paper's footnote: 1 - FP / (FP + TP), the share of interventions needed")
    elif flip:
        ax.set_xlabel("fraction of motions with intervention (1 - autonomy)")
    else:
        ax.set_xlabel("autonomy (fraction of motions without intervention)")
    ax.set_ylabel("fraction of crashes (within 2 s) averted")
    ax.grid(alpha=0.3, lw=0.5)
    ax.legend(fontsize=7, loc="lower left" if not flip else "lower right", ncol=2, framealpha=0.9)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


