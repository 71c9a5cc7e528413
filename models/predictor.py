"""The action-conditioned collision predictor f_w(x, A) [III-D].

Architecture (docs/architecture.md "The model", paper section III-D):

* image ``(B, 3, 36, 64)`` -> conv 8x8/4 (32) -> conv 4x4/2 (64) -> conv 3x3/2 (64) ->
  conv 3x3/2 (64), ReLU after each; the paddings 2/1/1/1 keep every spatial size positive:
  36x64 -> 9x16 -> 4x8 -> 2x4 -> 1x2; flatten (128) -> FC 256 (ReLU).
* The image feature *initialises the LSTM state*: ``[h_0, c_0] = W_init f + b`` with
  ``h_0 = tanh(.)`` (as in Kahn et al.'s generalized computation graphs, which the paper builds
  on): the LSTM then reads the action sequence step by step.
* Each steering value ``a_t`` is embedded by a shared ``Linear(1 -> 16)`` + ReLU.
* An LSTM (hidden size 128) runs over the 16 steps; per step FC 16 -> FC 16 -> one logit
  (ReLU between).  ``sigmoid(logit_t) = P(collided by step t)``.

The network is written as a *pure function* of a parameter dictionary
(:meth:`CollisionPredictor.functional`), with the LSTM unrolled by hand: no in-place operations on
parameters and no buffers, so ``torch.func.vmap`` over stacked weight samples works (``aten::lstm``
has no batching rule). The module's ``forward`` calls the same function with its own parameters.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ppl_ood.models.validate import HORIZON, IMAGE_CHW, MAX_PARAMETERS

# Layers whose *input* may be dropped by concrete dropout (name -> input width attribute).
DROPOUT_LAYERS: tuple[str, ...] = ("fc", "init", "head1", "head2")


MAX_WIDTH = 8192
"""Largest width a predictor's layer may have (a hand-edited config beyond it is refused
before any weight is allocated)."""


class CollisionPredictor(nn.Module):
    """Image + action sequence -> per-step collision logits ``(B, 16)``.

    Args:
        channels: Filters of the four conv layers.
        feature_dim: Width of the image feature (FC layer after the convs).
        embed_dim: Width of the per-step action embedding.
        hidden_dim: LSTM hidden size.
        head_dim: Width of the two per-step FC layers.
        horizon: Number of steps (16).
        image_shape: ``(C, H, W)`` of the input images.
    """

    def __init__(
        self,
        channels: tuple[int, int, int, int] = (32, 64, 64, 64),
        feature_dim: int = 256,
        embed_dim: int = 16,
        hidden_dim: int = 128,
        head_dim: int = 16,
        horizon: int = HORIZON,
        image_shape: tuple[int, int, int] = IMAGE_CHW,
    ) -> None:
        super().__init__()
        widths = {"feature_dim": feature_dim, "embed_dim": embed_dim, "hidden_dim": hidden_dim,
                  "head_dim": head_dim, "horizon": horizon}  # fmt: skip
        widths |= {f"channels[{i}]": c for i, c in enumerate(channels)}
        for key, v in widths.items():  # checked before any weight is allocated
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_WIDTH:
                raise ValueError(f"{key}: must be an integer in [1, {MAX_WIDTH}], got {v!r}")
        if len(channels) != 4:
            raise ValueError(f"channels: expected four filter counts, got {channels!r}")
        if len(image_shape) != 3 or any(
            isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_WIDTH
            for v in image_shape
        ):
            raise ValueError(
                f"image_shape: expected (C, H, W) in [1, {MAX_WIDTH}], got {image_shape!r}"
            )
        n = self.parameter_count(tuple(channels), feature_dim, embed_dim, hidden_dim, head_dim,
                                 tuple(image_shape))  # fmt: skip
        if n > MAX_PARAMETERS:  # each width may be fine and the network still gigabytes
            raise ValueError(
                f"channels, feature_dim, hidden_dim: these widths make a predictor of {n:,} "
                f"parameters, more than the {MAX_PARAMETERS:,} allowed; use narrower layers"
            )
        self.channels = tuple(int(c) for c in channels)
        self.feature_dim, self.embed_dim = int(feature_dim), int(embed_dim)
        self.hidden_dim, self.head_dim = int(hidden_dim), int(head_dim)
        self.horizon, self.image_shape = int(horizon), tuple(int(s) for s in image_shape)
        c_in = self.image_shape[0]
        c1, c2, c3, c4 = self.channels
        self.conv1 = nn.Conv2d(c_in, c1, 8, stride=4, padding=2)
        self.conv2 = nn.Conv2d(c1, c2, 4, stride=2, padding=1)
        self.conv3 = nn.Conv2d(c2, c3, 3, stride=2, padding=1)
        self.conv4 = nn.Conv2d(c3, c4, 3, stride=2, padding=1)
        h, w = self.conv_output_hw(self.image_shape[1:])
        if h < 1 or w < 1:
            raise ValueError(f"image_shape: {self.image_shape} is too small for the conv stack")
        self.flat_dim = c4 * h * w
        self.fc = nn.Linear(self.flat_dim, self.feature_dim)
        self.init = nn.Linear(self.feature_dim, 2 * self.hidden_dim)
        self.embed = nn.Linear(1, self.embed_dim)
        self.lstm = _LSTMParams(self.embed_dim, self.hidden_dim)
        self.head1 = nn.Linear(self.hidden_dim, self.head_dim)
        self.head2 = nn.Linear(self.head_dim, self.head_dim)
        self.out = nn.Linear(self.head_dim, 1)

    @classmethod
    def parameter_count(
        cls,
        channels: tuple[int, int, int, int],
        feature_dim: int,
        embed_dim: int,
        hidden_dim: int,
        head_dim: int,
        image_shape: tuple[int, int, int] = IMAGE_CHW,
    ) -> int:
        """The number of parameters of a predictor of these widths (computed, nothing built)."""
        c_in, (c1, c2, c3, c4) = image_shape[0], channels
        h, w = cls.conv_output_hw(image_shape[1:])
        convs = c_in * c1 * 64 + c1 + c1 * c2 * 16 + c2 + c2 * c3 * 9 + c3 + c3 * c4 * 9 + c4
        fc = max(h, 0) * max(w, 0) * c4 * feature_dim + feature_dim
        init = feature_dim * 2 * hidden_dim + 2 * hidden_dim
        lstm = 4 * hidden_dim * (embed_dim + hidden_dim + 1)
        heads = hidden_dim * head_dim + head_dim + head_dim * head_dim + head_dim + head_dim + 1
        return convs + fc + init + 2 * embed_dim + lstm + heads

    @staticmethod
    def conv_output_hw(hw: tuple[int, int]) -> tuple[int, int]:
        """Spatial size after the four convs (36x64 -> 1x2)."""
        h, w = hw
        for k, s, p in ((8, 4, 2), (4, 2, 1), (3, 2, 1), (3, 2, 1)):
            h, w = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
        return h, w

    def config(self) -> dict:
        """JSON-able constructor arguments."""
        return {
            "channels": list(self.channels),
            "feature_dim": self.feature_dim,
            "embed_dim": self.embed_dim,
            "hidden_dim": self.hidden_dim,
            "head_dim": self.head_dim,
            "horizon": self.horizon,
            "image_shape": list(self.image_shape),
        }

    @classmethod
    def from_config(cls, config: dict) -> CollisionPredictor:
        """Rebuild from :meth:`config`."""
        cfg = dict(config)
        cfg["channels"] = tuple(cfg.get("channels", (32, 64, 64, 64)))
        cfg["image_shape"] = tuple(cfg.get("image_shape", IMAGE_CHW))
        return cls(**cfg)

    def dropout_widths(self) -> dict[str, int]:
        """Input width of every layer that concrete dropout may drop (name -> width)."""
        return {
            "fc": self.flat_dim,
            "init": self.feature_dim,
            "head1": self.hidden_dim,
            "head2": self.head_dim,
        }

    def param_dict(self) -> OrderedDict[str, Tensor]:
        """The parameters by name, in registration order."""
        return OrderedDict(self.named_parameters())

    def forward(self, images: Tensor, actions: Tensor) -> Tensor:
        """Logits of P(collided by step t).

        Args:
            images: ``(B, 3, 36, 64)`` in ``[0, 1]``.
            actions: ``(B, 16)`` in ``[-1, 1]``.

        Returns:
            Logits ``(B, 16)``.
        """
        return self.functional(self.param_dict(), images, actions)

    @staticmethod
    def functional(
        p: dict[str, Tensor],
        images: Tensor,
        actions: Tensor,
        masks: dict[str, Tensor] | None = None,
    ) -> Tensor:
        """The network as a pure function of its parameters (vmap-able).

        Args:
            p: Parameters by name (``"conv1.weight"``, ...; see ``named_parameters()``).
            images: ``(B, 3, H, W)``.
            actions: ``(B, T)``.
            masks: Optional multiplicative input masks for the layers in ``DROPOUT_LAYERS``,
                each ``(B, width)`` (one per example) or ``(width,)`` (shared by the batch),
                already divided by the keep probability.

        Returns:
            Logits ``(B, T)``.
        """
        m = masks or {}
        x = F.relu(F.conv2d(images, p["conv1.weight"], p["conv1.bias"], stride=4, padding=2))
        x = F.relu(F.conv2d(x, p["conv2.weight"], p["conv2.bias"], stride=2, padding=1))
        x = F.relu(F.conv2d(x, p["conv3.weight"], p["conv3.bias"], stride=2, padding=1))
        x = F.relu(F.conv2d(x, p["conv4.weight"], p["conv4.bias"], stride=2, padding=1))
        x = x.flatten(1)  # (B, flat)
        if "fc" in m:
            x = x * m["fc"]
        feat = F.relu(F.linear(x, p["fc.weight"], p["fc.bias"]))  # (B, 256)
        if "init" in m:
            feat = feat * m["init"]
        h, c = F.linear(feat, p["init.weight"], p["init.bias"]).chunk(2, dim=-1)  # (B, H) each
        h = torch.tanh(h)
        a = F.relu(F.linear(actions.unsqueeze(-1), p["embed.weight"], p["embed.bias"]))  # (B,T,E)
        gx = F.linear(a, p["lstm.weight_ih"], p["lstm.bias"])  # (B, T, 4H)
        w_hh = p["lstm.weight_hh"]
        hs = []
        for t in range(gx.shape[1]):
            g = gx[:, t] + F.linear(h, w_hh)  # (B, 4H)
            i, f, gg, o = g.chunk(4, dim=-1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(gg)
            h = torch.sigmoid(o) * torch.tanh(c)
            hs.append(h)
        hseq = torch.stack(hs, dim=1)  # (B, T, H)
        if "head1" in m:
            hseq = hseq * m["head1"].unsqueeze(-2)  # (B, 1, H) or (1, H): shared over steps
        y = F.relu(F.linear(hseq, p["head1.weight"], p["head1.bias"]))  # (B, T, 16)
        if "head2" in m:
            y = y * m["head2"].unsqueeze(-2)
        y = F.relu(F.linear(y, p["head2.weight"], p["head2.bias"]))
        return F.linear(y, p["out.weight"], p["out.bias"]).squeeze(-1)  # (B, T)

    def fan_in(self) -> dict[str, int]:
        """Fan-in of the layer each parameter belongs to (biases share their weight's)."""
        out: dict[str, int] = {}
        params = self.param_dict()
        for name, t in params.items():
            if t.dim() >= 2:
                out[name] = t.numel() // t.shape[0]
        for name, t in params.items():
            if t.dim() < 2:
                layer = name.rsplit(".", 1)[0]
                weights = [v for k, v in out.items() if k.startswith(layer + ".weight")]
                out[name] = max(weights) if weights else 1
        return out


class _LSTMParams(nn.Module):
    """Parameters of one LSTM layer (gate order i, f, g, o as in ``torch.nn.LSTM``)."""

    def __init__(self, input_dim: int, hidden_dim: int) -> None:
        super().__init__()
        k = hidden_dim**-0.5
        self.weight_ih = nn.Parameter(torch.empty(4 * hidden_dim, input_dim).uniform_(-k, k))
        self.weight_hh = nn.Parameter(torch.empty(4 * hidden_dim, hidden_dim).uniform_(-k, k))
        bias = torch.empty(4 * hidden_dim).uniform_(-k, k)
        bias[hidden_dim : 2 * hidden_dim] = 1.0  # forget-gate bias 1 (Jozefowicz et al. 2015)
        self.bias = nn.Parameter(bias)
