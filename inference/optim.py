"""One fused Adam for SVI: the same update as ``pyro.optim.Adam`` with less Python overhead.

``pyro.optim.Adam`` builds one torch optimiser per parameter tensor and steps them one by one.
:class:`FusedAdam` is still a ``pyro.optim.PyroOptim`` (so ``pyro.infer.SVI`` takes it), but it
adds every new parameter to a *single* ``torch.optim.Adam`` (``foreach`` kernels). Its state can
be exported as named tensors for checkpoints without pickle (:meth:`FusedAdam.state_tensors`)
and staged back before the first step of a resumed run (:meth:`FusedAdam.load_state_tensors`).
"""

from __future__ import annotations

import pyro
import torch
from pyro.optim import PyroOptim
from torch import Tensor


class FusedAdam(PyroOptim):
    """A ``PyroOptim`` that drives *one* ``torch.optim.Adam`` over all parameters.

    Args:
        optim_args: Keyword arguments of ``torch.optim.Adam`` (``lr``, ``betas``, ...).
    """

    def __init__(self, optim_args: dict) -> None:
        super().__init__(torch.optim.Adam, dict(optim_args))
        self._opt: torch.optim.Optimizer | None = None
        self._known: set[int] = set()
        self._pending: dict[int, dict[str, Tensor]] = {}

    def __call__(self, params, *args, **kwargs) -> None:
        """One Adam step of ``params`` (those seen for the first time join the optimiser)."""
        new = [p for p in params if id(p) not in self._known]
        if new:
            new.sort(key=lambda p: pyro.get_param_store().param_name(p) or "")
            if self._opt is None:
                self._opt = torch.optim.Adam(new, **self.pt_optim_args)
            else:
                self._opt.add_param_group({"params": new})
            for p in new:
                self._known.add(id(p))
                if id(p) in self._pending:  # saved state, put where the parameter is
                    st = self._pending.pop(id(p))
                    # (Adam keeps its step count on the CPU unless capturable)
                    self._opt.state[p] = {
                        k: v if k == "step" else v.to(p.device) for k, v in st.items()
                    }
        self._opt.step()

    def state_tensors(self, names: dict[int, str]) -> dict[str, Tensor]:
        """Adam state as ``{"<param name>.<key>": tensor}`` (``names``: ``id(param) -> name``)."""
        out = {}
        if self._opt is None:
            return out
        for p, st in self._opt.state.items():
            if id(p) not in names:
                continue
            for k, v in st.items():
                out[f"{names[id(p)]}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
        return out

    def load_state_tensors(self, tensors: dict[str, Tensor], params: dict[str, Tensor]) -> None:
        """Stage saved state for ``params`` (``name -> param``); used at their first step.

        Raises:
            ValueError: If a moment (``exp_avg``, ``exp_avg_sq``) has not its parameter's shape,
                or ``step`` is not one number (a damaged state; nothing is staged then).
        """
        staged = {}
        for name, p in params.items():
            st = {
                k[len(name) + 1 :]: v.clone()
                for k, v in tensors.items()
                if k.startswith(name + ".") and "." not in k[len(name) + 1 :]
            }
            for key, v in st.items():
                if key == "step" and v.numel() != 1:
                    raise ValueError(f"optim.{name}.step has {v.numel()} values, not one")
                if key != "step" and v.shape != p.shape:
                    raise ValueError(
                        f"optim.{name}.{key} has shape {list(v.shape)}, not {list(p.shape)}"
                    )
            if st:
                staged[id(p)] = st
        self._pending.update(staged)
