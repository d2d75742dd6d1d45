"""Exact shortest open paths through a set of points (the TSP baselines and the expert).

The ground robot starts at ``start`` and must visit every point once, without returning: an
open-path TSP with a fixed start. :func:`shortest_open_path` solves it exactly by the
Held–Karp dynamic programme over subsets, ``O(2^k k²)`` (``k = 10`` in a few milliseconds);
:func:`enumerate_open_paths` is the exhaustive reference (``k!`` orders) the tests hold it to.
"""

from __future__ import annotations

import itertools

import numpy as np


def path_length(start, points, order) -> float:
    """Length of the path ``start → points[order[0]] → points[order[1]] → …``."""
    pts = np.asarray(points, dtype=float)
    seq = np.vstack([np.asarray(start, dtype=float)[None], pts[list(order)]])
    return float(np.linalg.norm(np.diff(seq, axis=0), axis=1).sum())


def enumerate_open_paths(start, points) -> tuple[tuple[int, ...], float]:
    """The best visiting order by trying all ``k!`` of them (the reference; keep ``k`` small)."""
    k = len(points)
    if k == 0:
        return (), 0.0
    best = min(itertools.permutations(range(k)), key=lambda o: path_length(start, points, o))
    return tuple(int(i) for i in best), path_length(start, points, best)


def shortest_open_path(start, points) -> tuple[tuple[int, ...], float]:
    """The optimal visiting order of ``points`` ``(k, 2)`` from ``start`` ``(2,)``, and its length.

    Held–Karp: ``C[S, j]`` is the shortest path from ``start`` through the subset ``S`` ending
    at ``j ∈ S``; ``C[{j}, j] = |start - p_j|``, ``C[S, j] = min_{i ∈ S∖{j}} C[S∖{j}, i] + |p_i - p_j|``.
    Ties go to the lowest index, so the result is deterministic.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    k = len(pts)
    if k == 0:
        return (), 0.0
    if k > 16:
        raise ValueError(f"shortest_open_path: {k} points is too many for the exact solver (at most 16)")
    s = np.asarray(start, dtype=float).reshape(2)
    D = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    full = 1 << k
    C = np.full((full, k), np.inf)
    parent = np.full((full, k), -1, dtype=int)
    for j in range(k):
        C[1 << j, j] = np.linalg.norm(pts[j] - s)
    for S in range(1, full):
        members = [j for j in range(k) if S >> j & 1]
        if len(members) < 2:
            continue
        for j in members:
            prev = S & ~(1 << j)
            cand = C[prev] + D[:, j]
            cand[[i for i in range(k) if not prev >> i & 1]] = np.inf
            i = int(np.argmin(cand))
            C[S, j], parent[S, j] = cand[i], i
    j = int(np.argmin(C[full - 1]))
    length = float(C[full - 1, j])
    order, S = [], full - 1
    while j >= 0:
        order.append(j)
        S, j = S & ~(1 << j), parent[S, j]
    return tuple(reversed(order)), length
