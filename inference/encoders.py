r"""Encoder posteriors :math:`p(z \mid x^*)`: where the VAE latent of a test image comes from.

An encoder posterior is a small class registered by name
(:func:`~ppl_ood.registry.register_encoder`);
:func:`~ppl_ood.inference.predictive.posterior_predictive` asks it for ``z`` and shares every line
after that (decode, predictor, time to collision). The built-ins:

* ``amortized``: the VAE's recognition network :math:`q_\phi(z \mid x^*)` (the paper's method),
  given to :class:`pyro.infer.Predictive` as a guide;
* ``mcmc``: HMC on :math:`p(z)\,p_\theta(x^* \mid z)` started at the encoder mean
  (:mod:`ppl_ood.inference.mcmc`), the paper's suggested mitigation [VI];
* ``smc``: tempered sequential Monte Carlo on the same target from the Laplace approximation
  at the mode found from the encoder mean (:mod:`ppl_ood.inference.smc`); it also estimates
  :math:`\log p(x^*)`;
* ``ensemble``: the amortized posterior of an ensemble of K VAEs (the run's VAE and those of
  its other seeds): a member per particle, then that member's :math:`q_\phi(z \mid x^*)` and
  decoder, so the analogues spread where the VAEs disagree (not in the paper);
* ``none``: no VAE; the predictor reads x* itself (the paper's "without VAE" rows).

A new one subclasses :class:`EncoderPosterior` and implements :meth:`~EncoderPosterior.draw`
returning :class:`EncoderDraws` with ``z`` of shape (S, B, D); ``options`` are its constructor
arguments (from ``--encoder-option KEY=VALUE`` or an experiment's ``[encoders.NAME]`` table).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any, ClassVar

from torch import Tensor

from ppl_ood.registry import ENCODERS, register_encoder


@dataclass
class EncoderDraws:
    r"""What an encoder posterior gives the posterior predictive for B images.

    Attributes:
        z: (S, B, D) draws of :math:`z \sim p(z \mid x^*)`, or ``None`` when ``use_guide`` (the
            amortized guide draws them inside the predictive) or without a VAE.
        use_guide: Draw z from the VAE guide :math:`q_\phi(z \mid x^*)` inside the predictive.
        diagnostics: Per-image arrays (B,) worth storing (``r_hat``, ``ess``, ``divergences``).
        record: The method's own record (e.g. an :class:`~ppl_ood.inference.mcmc.MCMCResult`).
        vae: The generative model that encodes (with ``use_guide``) and decodes these draws
            in place of the VAE given to :meth:`EncoderPosterior.draw` (an ensemble of VAEs,
            :class:`~ppl_ood.models.vae.VAEEnsemble`), or ``None``: that VAE.
    """

    z: Tensor | None = None
    use_guide: bool = False
    diagnostics: dict[str, Tensor] = field(default_factory=dict)
    record: Any = None
    vae: Any = None


class EncoderPosterior:
    """Base class of an encoder posterior. Subclasses implement :meth:`draw`.

    Class attributes:
        name: The registered name (set by ``register_encoder``).
        needs_vae: Whether it reads the VAE (``False`` only for ``none``).
        stochastic: Whether its z differ between samples (decides the default decision rule).
        record_option: The option naming a folder where it writes its own record (``out_dir``
            for ``mcmc``: arviz InferenceData), or None. ``ppl-ood predict`` gives one folder
            per batch there.
        cache_option: The option naming a folder where it keeps its draws for reuse
            (``cache_dir`` for ``smc``), or None. An experiment points it into the seed's folder,
            so that the families evaluated on the same images share one run of the sampler.
        members_option: The option naming the checkpoint folders of further VAEs it reads
            (``members`` for ``ensemble``), or None. An experiment fills it, unless its table
            names them, with the VAEs of the run's other seeds; prediction requests hold the
            checkpoints' SHA-256, so a retrained member makes its rows stale.
    """

    name: ClassVar[str] = ""
    needs_vae: ClassVar[bool] = True
    stochastic: ClassVar[bool] = True
    record_option: ClassVar[str | None] = None
    cache_option: ClassVar[str | None] = None
    members_option: ClassVar[str | None] = None

    def __init__(self, **options: Any) -> None:
        if options:
            raise ValueError(
                f"encoder {self.name!r}: unknown option(s) {sorted(options)}; it takes none"
            )

    def options(self) -> dict[str, Any]:
        """The JSON-able options this encoder was built with (recorded in results)."""
        return {}

    def draw(self, vae: Any, images: Tensor, num_samples: int, seed: int | None) -> EncoderDraws:
        """Draw S latents per image.

        Args:
            vae: The VAE (``None`` only when ``needs_vae`` is ``False``).
            images: (B, 3, 36, 64) test images x* in [0, 1].
            num_samples: S.
            seed: The predictive's seed (``None``: the current global state).

        Returns:
            The :class:`EncoderDraws`.
        """
        raise NotImplementedError


ENCODERS.bind(EncoderPosterior)


@register_encoder("amortized")
class AmortizedEncoder(EncoderPosterior):
    r"""The VAE's recognition network :math:`q_\phi(z \mid x^*)` (the paper's method)."""

    def draw(self, vae, images, num_samples, seed):
        """Z is drawn by the amortized guide inside the predictive."""
        return EncoderDraws(use_guide=True)


@register_encoder("none")
class NoEncoder(EncoderPosterior):
    """No VAE: the predictor reads x* itself (prior Bayesian-network baselines)."""

    needs_vae = False
    stochastic = False

    def draw(self, vae, images, num_samples, seed):
        """No latent at all."""
        return EncoderDraws()


@register_encoder("mcmc")
class MCMCEncoder(EncoderPosterior):
    r"""HMC on :math:`p(z)\,p_\theta(x^* \mid z)` started at the encoder mean.

    Options are those of :func:`~ppl_ood.inference.mcmc.mcmc_encoder_posterior` except
    ``num_samples`` (the predictive's S): ``warmup_steps``, ``num_chains``, ``out_dir``, ...
    """

    record_option = "out_dir"

    def __init__(self, **options: Any) -> None:
        from ppl_ood.inference.mcmc import mcmc_encoder_posterior

        self._options = _sampler_options("mcmc", mcmc_encoder_posterior, options)

    def options(self) -> dict[str, Any]:
        """The options (``out_dir`` as a string)."""
        return {k: str(v) if k == "out_dir" else v for k, v in self._options.items()}

    def draw(self, vae, images, num_samples, seed):
        """HMC draws, (S, B, D), with R-hat, ESS and divergences per image."""
        from ppl_ood.inference.mcmc import mcmc_encoder_posterior

        opts = dict(self._options)
        opts.setdefault("seed", seed)
        res = mcmc_encoder_posterior(vae, images, num_samples=num_samples, **opts)
        return EncoderDraws(
            z=res.samples.transpose(0, 1),  # (B, S, D) -> (S, B, D)
            diagnostics={"r_hat": res.r_hat, "ess": res.ess, "divergences": res.divergences},
            record=res,
        )


@register_encoder("ensemble")
class EnsembleEncoder(EncoderPosterior):
    r"""The amortized posterior of an ensemble of K VAEs: member, then its :math:`q_\phi`.

    The given VAE is member 0; ``members`` names the checkpoint folders of the others (an
    experiment fills it with the VAEs of the run's other seeds). Together they form one
    :class:`~ppl_ood.models.vae.VAEEnsemble`: in the joint model each particle draws a member
    m uniformly (the site ``member``), then z from member m's encoder and x from its decoder.
    The particles are given to the members in turn (stratified: S/K each), so the analogues of
    an image spread across members wherever the VAEs disagree about it. Members are equally
    weighted, as in a deep ensemble; weighting them by their evidence :math:`p_m(x^*)` would
    put the weight on the member most confident about the image, the opposite of the aim.
    With no members it is the amortized encoder of the one VAE.

    Options:
        members: Checkpoint folders of the other VAEs (a list of paths).
    """

    members_option = "members"

    def __init__(self, members: list | tuple = (), **options: Any) -> None:
        super().__init__(**options)  # refuses any other option
        if isinstance(members, (str, bytes)) or not isinstance(members, (list, tuple)):
            raise ValueError(
                f"encoder 'ensemble': members must be a list of VAE checkpoint folders, got "
                f"{type(members).__name__} {members!r}; write members = [\"DIR\", ...]"
            )
        self._members = [str(p) for p in members]
        self._loaded: list[Any] | None = None

    def options(self) -> dict[str, Any]:
        """The options (the members' folders)."""
        return {"members": list(self._members)}

    def draw(self, vae, images, num_samples, seed):
        """The ensemble's guide draws z inside the predictive (members loaded once per process)."""
        from ppl_ood.models.vae import VAEEnsemble

        if self._loaded is None:
            self._loaded = [_member_vae(p) for p in self._members]
        members = [vae, *(m.to(images.device) for m in self._loaded)]
        return EncoderDraws(use_guide=True, vae=VAEEnsemble(members))


def _member_vae(path: str) -> Any:
    """A member VAE from its checkpoint folder, loaded once per process while the file stays.

    A prediction stage builds the encoder anew for every batch; the members are read once.
    """
    from pathlib import Path

    st = (Path(path) / "model.safetensors").stat()
    return _load_member(str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=16)
def _load_member(path: str, size: int, mtime_ns: int) -> Any:
    from ppl_ood.models.io import load_vae

    return load_vae(path)


def _sampler_options(name: str, fn: Any, options: dict, extra: tuple[str, ...] = ()) -> dict:
    """``options`` checked against ``fn``'s keywords (less the inputs and ``num_samples``)."""
    import inspect

    valid = [
        p
        for p in inspect.signature(fn).parameters
        if p not in ("vae", "decoder", "images", "num_samples")
    ] + list(extra)
    if "num_samples" in options:
        raise ValueError(f"encoder {name!r}: do not set num_samples; it is the predictive's S")
    bad = sorted(set(options) - set(valid))
    if bad:
        raise ValueError(f"encoder {name!r}: unknown option(s) {bad}; valid options are {valid}")
    return dict(options)


class BadCacheWarning(UserWarning):
    """A cache file of an encoder that is not sound and is recomputed (the message names it)."""


@register_encoder("smc")
class SMCEncoder(EncoderPosterior):
    r"""Tempered SMC on :math:`p(z)\,p_\theta(x^* \mid z)` (:mod:`ppl_ood.inference.smc`).

    Options are those of :func:`~ppl_ood.inference.smc.smc_encoder_posterior` except
    ``num_samples`` (the predictive's S), plus ``cache_dir``: a folder where the draws of each
    (VAE, images, S, seed, options) are kept as safetensors, so that every family evaluated on
    the same images reuses one SMC run (the experiments set it). A cached file is sealed (its
    safetensors metadata holds :func:`ppl_ood.config.arrays_sha256` of its tensors) and read only
    when the seal matches and every tensor has the shape, dtype and finite values a fresh run
    gives (z (S, B, D), each of :data:`~ppl_ood.inference.smc.DIAGNOSTICS` (B,)); any other file
    (unreadable, unsealed, edited, NaN or wrong-size z) is recomputed and replaced, with a
    :class:`BadCacheWarning` naming it.
    """

    record_option = "out_dir"
    cache_option = "cache_dir"

    def __init__(self, **options: Any) -> None:
        from ppl_ood.inference.smc import smc_encoder_posterior

        self._options = _sampler_options("smc", smc_encoder_posterior, options, ("cache_dir",))
        self._vae_hash: dict[int, str] = {}

    def options(self) -> dict[str, Any]:
        """The options (paths as strings)."""
        return {
            k: str(v) if k in ("out_dir", "cache_dir") else v for k, v in self._options.items()
        }

    def _key(self, vae: Any, images: Tensor, num_samples: int, seed: int | None) -> str:
        import hashlib
        import json

        h = self._vae_hash.get(id(vae))
        if h is None:
            dig = hashlib.sha256()
            for name, t in sorted(vae.state_dict().items()):
                dig.update(name.encode())
                dig.update(t.detach().cpu().contiguous().numpy().tobytes())
            h = self._vae_hash[id(vae)] = dig.hexdigest()
        opts = {k: v for k, v in self.options().items() if k not in ("out_dir", "cache_dir")}
        dig = hashlib.sha256(h.encode())
        dig.update(images.detach().cpu().float().contiguous().numpy().tobytes())
        dig.update(json.dumps([num_samples, seed, opts], sort_keys=True).encode())
        return dig.hexdigest()[:32]

    def _read_cache(self, path: Any, vae: Any, images: Tensor, num_samples: int):
        """The cached draws of ``path`` if sound, else None (a warning says why, but if absent)."""
        import warnings

        import torch
        from safetensors import SafetensorError, safe_open

        from ppl_ood.config import SEAL, arrays_sha256
        from ppl_ood.inference.smc import DIAGNOSTICS

        if not path.is_file():
            return None
        try:
            with safe_open(str(path), framework="pt") as f:
                seal = (f.metadata() or {}).get(SEAL)
                t = {k: f.get_tensor(k) for k in f.keys()}
        except (SafetensorError, OSError, ValueError, RuntimeError) as err:
            problem = f"not a readable safetensors file ({type(err).__name__})"
        else:
            b, d = images.shape[0], getattr(vae, "latent_dim", None)
            want = {"z": (num_samples, b, d)} | {k: (b,) for k in DIAGNOSTICS}
            problem = None
            if seal is None:
                problem = f"has no {SEAL} (written before the cache was sealed)"
            elif seal != arrays_sha256({}, {k: v.numpy() for k, v in t.items()}):
                problem = f"does not match its {SEAL} (edited by hand or corrupted)"
            elif set(t) != set(want):
                problem = f"holds tensors {sorted(t)}, not {sorted(want)}"
            else:
                for k, shape in want.items():
                    v, got = t[k], tuple(t[k].shape)
                    fits = len(got) == len(shape)
                    if not fits or any(n not in (None, g) for g, n in zip(got, shape)):
                        problem = f"{k} has shape {got}, not {shape}"
                    elif v.is_floating_point() and not bool(torch.isfinite(v).all()):
                        problem = f"{k} holds values that are not finite"
                    elif k == "z" and not v.is_floating_point():
                        problem = f"z has dtype {v.dtype}, not floating point"
                    if problem:
                        break
        if problem is not None:
            warnings.warn(
                f"{path}: {problem}; recomputing the SMC draws and replacing the file",
                BadCacheWarning,
                stacklevel=3,
            )
            return None
        dev = images.device
        z = t.pop("z")
        return EncoderDraws(z=z.to(dev), diagnostics={k: v.to(dev) for k, v in t.items()})

    def draw(self, vae, images, num_samples, seed):
        """SMC draws, (S, B, D), with log p(x*), temperatures, ESS and acceptance per image."""
        from pathlib import Path

        from safetensors.torch import save

        from ppl_ood.atomic import write_bytes_atomic
        from ppl_ood.config import SEAL, arrays_sha256
        from ppl_ood.inference.smc import smc_encoder_posterior

        opts = dict(self._options)
        cache = opts.pop("cache_dir", None)
        path = None
        if cache is not None and seed is not None:
            path = Path(cache) / f"smc-{self._key(vae, images, num_samples, seed)}.safetensors"
            cached = self._read_cache(path, vae, images, num_samples)
            if cached is not None:
                return cached
        opts.setdefault("seed", seed)
        res = smc_encoder_posterior(vae, images, num_samples=num_samples, **opts)
        z = res.samples.transpose(0, 1).contiguous()  # (B, S, D) -> (S, B, D)
        diagnostics = res.diagnostics()
        if path is not None:
            tensors = {"z": z.cpu(), **{k: v.detach().cpu() for k, v in diagnostics.items()}}
            tensors = {k: v.contiguous() for k, v in tensors.items()}
            seal = arrays_sha256({}, {k: v.numpy() for k, v in tensors.items()})
            path.parent.mkdir(parents=True, exist_ok=True)
            write_bytes_atomic(path, save(tensors, metadata={SEAL: seal}))
        return EncoderDraws(z=z, diagnostics=diagnostics, record=res)


def get_encoder(
    encoder: str | EncoderPosterior, arg: str = "encoder", **options: Any
) -> EncoderPosterior:
    """An encoder posterior from its registered name (with options) or an instance.

    Raises:
        UnknownNameError: For an unregistered name (the message lists the registered ones).
        ValueError: For options the encoder does not take.
    """
    if isinstance(encoder, EncoderPosterior):
        if options:
            raise ValueError(f"{arg}: options are given with a name, not with an instance")
        return encoder
    cls = ENCODERS.get(encoder, arg)
    return cls(**options)


def repeat_z(loc: Tensor, num_samples: int) -> Tensor:
    """(B, D) -> (S, B, D): the same latent for every sample (a helper for point encoders)."""
    return loc.unsqueeze(0).expand(num_samples, *loc.shape).contiguous()


__all__ = [
    "AmortizedEncoder",
    "BadCacheWarning",
    "EncoderDraws",
    "EncoderPosterior",
    "EnsembleEncoder",
    "MCMCEncoder",
    "NoEncoder",
    "SMCEncoder",
    "get_encoder",
    "repeat_z",
]
