"""The paper's figures from saved numpy arrays (Figs. 3-9), with matplotlib's Agg canvas.

Each function takes numpy arrays (no torch, pyro or pybullet here) and returns a
:class:`matplotlib.figure.Figure`; :func:`save_figure` writes it as a PNG atomically. Figures are
built on :class:`~matplotlib.figure.Figure` with an Agg canvas attached, never through
``pyplot``: no global state, no backend switch for a caller who chose another one, and no
figure kept alive by a pyplot registry.

=====================================  ==========================================================
function                               paper
=====================================  ==========================================================
:func:`curves_figure`                  Figs. 4 and 6: crashes averted against autonomy
:func:`reconstructions_figure`         Figs. 3 and 7: images with sampled VAE reconstructions
:func:`nll_histogram_figure`           Fig. 8: histograms of the VAE's NLL per split
:func:`latent_map_figure`              Fig. 9: 2-D map of sampled latents and density differences
:func:`drive_uncertainty_figure`       Fig. 5: a drive on the top-down map, coloured by uncertainty
:func:`drive_uncertainty_panels`       Fig. 5 (a) and (b) side by side on one colour scale
:func:`rule_scatter_figure`            teaching: mean vs std of the TTC with the rule's lines
:func:`ttc_histogram_figure`           teaching: TTC samples of familiar and unfamiliar images
:func:`curve_fan_figure`               teaching: the S sampled collision curves of one motion
:func:`drive_animation`                ``ppl-ood drive``: a closed-loop drive as a GIF
=====================================  ==========================================================
"""

from ppl_ood.figures.closed_loop import DriveFrames, drive_animation, drive_frame
from ppl_ood.figures.common import DPI, FAMILY_COLOURS, NLL_COLOUR, save_figure
from ppl_ood.figures.curves import CurveAxis, curves_figure, family_key
from ppl_ood.figures.drives import Drive, drive_uncertainty_figure, drive_uncertainty_panels
from ppl_ood.figures.images import NLLUnit, nll_histogram_figure, reconstructions_figure
from ppl_ood.figures.latent import latent_map_figure
from ppl_ood.figures.teaching import curve_fan_figure, rule_scatter_figure, ttc_histogram_figure
from ppl_ood.figures.training import learning_curves_figure

__all__ = [
    "learning_curves_figure",
    "DPI",
    "FAMILY_COLOURS",
    "NLL_COLOUR",
    "CurveAxis",
    "Drive",
    "DriveFrames",
    "NLLUnit",
    "curve_fan_figure",
    "curves_figure",
    "drive_animation",
    "drive_frame",
    "drive_uncertainty_figure",
    "drive_uncertainty_panels",
    "family_key",
    "latent_map_figure",
    "nll_histogram_figure",
    "reconstructions_figure",
    "rule_scatter_figure",
    "save_figure",
    "ttc_histogram_figure",
]
