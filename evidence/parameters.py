"""Flat parameter vectors: their layout in named blocks, and a functional multilayer perceptron.

Every policy class keeps its parameters ``θ`` in one flat ``(d,)`` vector, the variable of the
Laplace approximation. A :class:`Layout` cuts it into named :class:`Block`\\ s. Each block belongs
to a prior group (one prior precision per group, e.g. ``world`` and ``task``, so that the prior
volume splits as ``V_world · V_task``) and is either ``linear`` — an affine layer's augmented weight
``[W | b]`` of shape ``(out, in + 1)`` stored row-major, which the Kronecker-factored curvature
treats as one Kronecker product — or ``dense``, any other parameters.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Block:
    """A named piece of ``θ``: ``shape`` is ``(out, in + 1)`` for ``linear`` blocks, ``(n,)`` for ``dense`` ones."""

    name: str
    shape: tuple[int, ...]
    group: str
    kind: str = "dense"

    def __post_init__(self):
        if self.kind not in ("dense", "linear"):
            raise ValueError(f"block {self.name!r}: kind must be 'dense' or 'linear', got {self.kind!r}")
        if self.kind == "linear" and len(self.shape) != 2:
            raise ValueError(f"linear block {self.name!r} needs shape (out, in + 1), got {self.shape}")

    @property
    def size(self) -> int:
        n = 1
        for s in self.shape:
            n *= s
        return n


class Layout:
    """The blocks of a flat parameter vector, in order, with their offsets."""

    def __init__(self, blocks: Sequence[Block]):
        names = [b.name for b in blocks]
        if len(set(names)) != len(names):
            raise ValueError(f"block names must be unique, got {names}")
        self.blocks = tuple(blocks)
        self.slices: dict[str, slice] = {}
        offset = 0
        for b in self.blocks:
            self.slices[b.name] = slice(offset, offset + b.size)
            offset += b.size
        self.dim = offset

    @property
    def groups(self) -> tuple[str, ...]:
        """The prior groups, in order of first appearance."""
        return tuple(dict.fromkeys(b.group for b in self.blocks))

    def unflatten(self, theta: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{block name: tensor of the block's shape}`` views of ``theta`` ``(d,)``."""
        if theta.shape != (self.dim,):
            raise ValueError(f"theta must be ({self.dim},) for this layout, got {tuple(theta.shape)}")
        return {b.name: theta[self.slices[b.name]].reshape(b.shape) for b in self.blocks}

    def group_index(self) -> torch.Tensor:
        """``(d,)`` the index into :attr:`groups` of every parameter."""
        groups = self.groups
        return torch.cat([torch.full((b.size,), groups.index(b.group), dtype=torch.int64) for b in self.blocks])

    def group_sizes(self) -> dict[str, int]:
        """Number of parameters in each prior group."""
        out = dict.fromkeys(self.groups, 0)
        for b in self.blocks:
            out[b.group] += b.size
        return out


ACTIVATIONS = {"tanh": torch.tanh, "relu": torch.relu, "identity": lambda x: x}


class MLP:
    """A functional perceptron ``sizes[0] → … → sizes[-1]`` whose weights are blocks of ``θ``.

    Hidden layers use ``activation``; the last layer is affine. With ``record`` (a list) every
    layer appends ``(block name, input augmented with a column of ones (N, in + 1), pre-activation (N, out))``,
    what the Kronecker-factored curvature needs.
    """

    def __init__(self, prefix: str, sizes: Sequence[int], group: str, activation: str = "tanh"):
        if len(sizes) < 2 or any(int(s) < 1 for s in sizes):
            raise ValueError(f"MLP {prefix!r}: sizes must be at least (in, out) of positive widths, got {tuple(sizes)}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"MLP {prefix!r}: activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        self.prefix = prefix
        self.sizes = tuple(int(s) for s in sizes)
        self.group = group
        self.activation = ACTIVATIONS[activation]

    def blocks(self) -> list[Block]:
        """One ``linear`` block per layer, named ``{prefix}.{i}``."""
        return [Block(f"{self.prefix}.{i}", (o, n + 1), self.group, "linear")
                for i, (n, o) in enumerate(zip(self.sizes[:-1], self.sizes[1:]))]

    def __call__(self, params: dict[str, torch.Tensor], x: torch.Tensor, record: list | None = None) -> torch.Tensor:
        """``x`` ``(N, sizes[0])`` → ``(N, sizes[-1])``."""
        n_layers = len(self.sizes) - 1
        h = x
        for i in range(n_layers):
            name = f"{self.prefix}.{i}"
            w = params[name]
            a = torch.cat([h, torch.ones_like(h[:, :1])], dim=1)
            s = a @ w.T
            if record is not None:
                record.append((name, a, s))
            h = self.activation(s) if i < n_layers - 1 else s
        return h
