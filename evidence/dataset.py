"""The data a policy class explains: (context, action) pairs, with the world's gradient paths.

Row ``n`` of a :class:`PolicyDataset` is one decision of one robot at one step:

* ``context`` ``(N, C)``: the task context ``y`` the task factor reads (eq. ``policy``);
* ``gradients`` ``(N, P, A)`` and ``available`` ``(N, P)``: the AICON path gradients
  ``∇^p_a g_k`` of that step (eq. ``chain``) and which paths were available;
* ``raw`` ``(N, R)``: the raw observations an end-to-end network would read instead;
* ``inputs``: named tensors ``(N, ...)`` a task-scale class reads as they are (e.g. the fields of
  the :class:`wtfg.modulator.ModulatorInput` the trained modulator saw, :mod:`wtfg.evidence.networks`);
* the target, one of (or both): ``actions`` ``(N, A)``, a continuous command explained by a
  Gaussian likelihood, or ``choices`` ``(N,)``, a selected path index explained by a categorical one.

The task layer (recorded runs, demonstrations) only has to fill these tensors.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from types import MappingProxyType

import torch


class DatasetError(ValueError):
    """A dataset whose tensors do not fit together; the message names the tensor and the fix."""


@dataclass(frozen=True)
class PolicyDataset:
    """Decisions to explain. Tensors are converted to float64 (``choices`` to int64, ``available`` to bool).

    Args:
        context: ``(N, C)`` task context.
        actions: ``(N, A)`` continuous actions, or ``None``.
        choices: ``(N,)`` selected path indices in ``[0, P)``, or ``None``.
        gradients: ``(N, P, A)`` path gradients, or ``None`` (classes that need them say so).
        available: ``(N, P)`` availability of each path; all available when ``None``.
        raw: ``(N, R)`` raw observations for end-to-end classes, or ``None``.
        inputs: ``{name: (N, ...) tensor}`` further per-row inputs (floating ones converted to
            float64, the rest kept), or ``None``.
    """

    context: torch.Tensor
    actions: torch.Tensor | None = None
    choices: torch.Tensor | None = None
    gradients: torch.Tensor | None = None
    available: torch.Tensor | None = None
    raw: torch.Tensor | None = None
    inputs: Mapping[str, torch.Tensor] | None = None

    def __post_init__(self):
        def setf(name, value):
            object.__setattr__(self, name, value)

        context = torch.as_tensor(self.context, dtype=torch.float64)
        if context.ndim != 2:
            raise DatasetError(f"context must be (N, C), got shape {tuple(context.shape)}; reshape a single feature "
                               "to (N, 1)")
        n = context.shape[0]
        if n == 0:
            raise DatasetError("the dataset is empty: give at least one (context, action) pair")
        setf("context", context)
        if self.actions is None and self.choices is None:
            raise DatasetError("give the targets to explain: actions (N, A) and/or choices (N,)")
        for name, ndim in (("actions", 2), ("raw", 2), ("gradients", 3)):
            value = getattr(self, name)
            if value is None:
                continue
            value = torch.as_tensor(value, dtype=torch.float64)
            if value.ndim != ndim or value.shape[0] != n:
                raise DatasetError(f"{name} must have {ndim} dimensions and N={n} rows like context, got shape "
                                   f"{tuple(value.shape)}")
            setf(name, value)
        for name in ("context", "actions", "raw", "gradients"):
            value = getattr(self, name)
            if value is not None and not bool(torch.isfinite(value).all()):
                raise DatasetError(f"{name} holds NaN or inf values; drop or repair those rows first")
        if self.inputs is not None:
            inputs = {}
            for name, value in self.inputs.items():
                value = torch.as_tensor(value)
                if value.is_floating_point():
                    value = value.to(torch.float64)
                    if not bool(torch.isfinite(value).all()):
                        raise DatasetError(f"inputs[{name!r}] holds NaN or inf values; drop or repair those rows first")
                if value.ndim == 0 or value.shape[0] != n:
                    raise DatasetError(f"inputs[{name!r}] must have N={n} rows like context, got shape "
                                       f"{tuple(value.shape)}")
                inputs[name] = value
            setf("inputs", MappingProxyType(inputs))
        if self.gradients is not None:
            p = self.gradients.shape[1]
            available = (torch.ones(n, p, dtype=torch.bool) if self.available is None
                         else torch.as_tensor(self.available).to(torch.bool))
            if available.shape != (n, p):
                raise DatasetError(f"available must be (N, P) = {(n, p)} like gradients, got {tuple(available.shape)}")
            setf("available", available)
            if self.actions is not None and self.actions.shape[1] != self.gradients.shape[2]:
                raise DatasetError(f"actions have {self.actions.shape[1]} dimensions but gradients "
                                   f"{self.gradients.shape[2]}: the path gradients live in the action space")
        elif self.available is not None:
            raise DatasetError("available was given without gradients: it masks the gradient paths")
        if self.choices is not None:
            choices = torch.as_tensor(self.choices)
            if choices.ndim != 1 or choices.shape[0] != n or choices.is_floating_point():
                raise DatasetError(f"choices must be integer (N,) = ({n},), got {choices.dtype} {tuple(choices.shape)}")
            choices = choices.to(torch.int64)
            if self.gradients is None:
                raise DatasetError("choices select gradient paths: give gradients (N, P, A) too")
            p = self.gradients.shape[1]
            if bool((choices < 0).any()) or bool((choices >= p).any()):
                raise DatasetError(f"choices must index the P={p} paths, got values in "
                                   f"[{int(choices.min())}, {int(choices.max())}]")
            if not bool(self.available[torch.arange(n), choices].all()):
                bad = int((~self.available[torch.arange(n), choices]).nonzero()[0, 0])
                raise DatasetError(f"row {bad} chooses path {int(choices[bad])}, which is unavailable there; "
                                   "fix the availability mask or drop the row")
            setf("choices", choices)

    @classmethod
    def from_steps(cls, steps, context, actions=None, choices=None, raw=None) -> PolicyDataset:
        """Stack per-step :class:`wtfg.paths.ActionPaths` (one action's paths at each decision) into a dataset.

        Args:
            steps: ``N`` ``ActionPaths`` of one action, with the same paths in the same order.
            context: ``(N, C)``; ``actions`` ``(N, A)``, ``choices`` ``(N,)`` and ``raw`` ``(N, R)`` as in the class.

        >>> import torch
        >>> from wtfg.paths import ActionPaths, GradientPath
        >>> p = (GradientPath(("g", "x", "v")), GradientPath(("h", "x", "v")))
        >>> steps = [ActionPaths("v", p, torch.ones(2, 2), torch.tensor([True, False]))] * 3
        >>> data = PolicyDataset.from_steps(steps, context=torch.zeros(3, 1), actions=torch.zeros(3, 2))
        >>> tuple(data.gradients.shape), data.available[:, 1].tolist()
        ((3, 2, 2), [False, False, False])
        """
        steps = list(steps)
        if not steps:
            raise DatasetError("from_steps needs at least one step")
        traces = [tuple(p.trace for p in s.paths) for s in steps]
        if any(t != traces[0] for t in traces):
            bad = next(i for i, t in enumerate(traces) if t != traces[0])
            raise DatasetError(f"step {bad} has other gradient paths than step 0; stack steps of one graph and "
                               "one action (or pad the missing paths as unavailable)")
        gradients = torch.stack([torch.as_tensor(s.gradients, dtype=torch.float64) for s in steps])
        available = torch.stack([torch.as_tensor(s.available, dtype=torch.bool) for s in steps])
        return cls(context=context, actions=actions, choices=choices, gradients=gradients, available=available,
                   raw=raw)

    def __len__(self) -> int:
        return self.context.shape[0]

    @property
    def n_paths(self) -> int:
        """``P``, the number of gradient paths (0 without gradients)."""
        return 0 if self.gradients is None else self.gradients.shape[1]

    def subset(self, index) -> PolicyDataset:
        """The rows ``index`` (a slice, an index tensor or a boolean mask) as a new dataset."""
        def rows(value):
            if value is None:
                return None
            if isinstance(value, Mapping):
                return {k: v[index] for k, v in value.items()}
            return value[index]

        return PolicyDataset(**{f.name: rows(getattr(self, f.name)) for f in fields(self)})

    def head(self, n: int) -> PolicyDataset:
        """The first ``n`` rows (a dataset-size sweep takes nested prefixes)."""
        if not 1 <= n <= len(self):
            raise DatasetError(f"head({n}) needs 1 <= n <= {len(self)}")
        return self.subset(slice(0, n))
