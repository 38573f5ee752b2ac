"""Clip ordering for walkthrough planning (DDN Algorithm 2): the exact best path and a greedy one.

Given score matrices ``scores [B, N, N]`` with ``scores[b, i, j]`` = how well clip j follows clip i
(higher is better; for DDN ``R_ij = Σ_a T(x_j | x_i, g(a)) · P(g(a) | x_i)``), an ordering is a
permutation ``perm [B, N]`` of the clips with ``perm[:, 0] == 0`` (the start) and
``perm[:, -1] == N - 1`` (the goal); its score is ``Σ_k S[perm[k], perm[k+1]]`` where ``S = scores``,
or ``S = log(scores)`` with ``log_scores=True`` — the product of the transition scores, the natural
objective when they are (unnormalised) probabilities; a zero score then forbids that transition.

:func:`exact_ordering` enumerates all ``(N-2)!`` orders of the middle clips as one tensor
(``7! = 5040`` for N = 9) and scores every batch element against all of them at once, as one matrix
product ``S.reshape(B, N·N) @ E`` with ``E [N·N, (N-2)!]`` the 0/1 edge-incidence matrix of the
orders (7x faster on CPU than N-1 gathers). No Python loop over the batch — only over batch
*chunks*, to bound memory at ``chunk_size · (N-2)!`` values. Forbidden transitions (``log 0``) are
counted by a second product and send a path to ``-inf`` exactly. Ties go to the lexicographically
first order. :func:`greedy_ordering` starts at clip 0, moves to the best-scoring unvisited middle
clip N-2 times, and ends at clip N-1 (the Visual Ordering baseline's decoder). Both run on the
device of ``scores``.

Examples:
    >>> import torch
    >>> R = torch.tensor([[[0., 1., 5., 0.],
    ...                    [0., 0., 0., 5.],
    ...                    [0., 5., 0., 1.],
    ...                    [0., 0., 0., 0.]]])
    >>> exact_ordering(R).tolist()   # 0 -> 2 -> 1 -> 3 scores 5 + 5 + 5
    [[0, 2, 1, 3]]
    >>> path_score(R, exact_ordering(R)).tolist()
    [15.0]
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import Any

import torch

from ddn_rl.utils.finite import all_finite

__all__ = ["MAX_CLIPS", "OrderingInputError", "exact_ordering", "greedy_ordering", "path_score", "middle_permutations"]

#: the largest N the exhaustive solver accepts ((N-2)! = 40320 orders at N = 10)
MAX_CLIPS = 10
_CHUNK_ELEMENTS = 1 << 22


class OrderingInputError(ValueError):
    """Score matrices the ordering solvers cannot use."""


@functools.lru_cache(maxsize=None)
def _middle_permutations_cpu(n: int) -> torch.Tensor:
    orders = [(0, *mid, n - 1) for mid in itertools.permutations(range(1, n - 1))]
    return torch.tensor(orders, dtype=torch.long).reshape(len(orders), n)


@functools.lru_cache(maxsize=None)
def _edge_incidence_cpu(n: int) -> torch.Tensor:
    """``E [n·n, P]`` with ``E[i·n + j, p] = 1`` iff order p moves from clip i to clip j."""
    perms = _middle_permutations_cpu(n)
    edges = perms[:, :-1] * n + perms[:, 1:]  # [P, n-1]
    inc = torch.zeros(n * n, perms.shape[0])
    inc[edges.reshape(-1), torch.arange(perms.shape[0]).repeat_interleave(n - 1)] = 1.0
    return inc


def middle_permutations(n: int, device: torch.device | str | None = None) -> torch.Tensor:
    """All ``(n-2)!`` orders of ``n`` clips with clip 0 first and clip n-1 last, lexicographic, ``[P, n]``.

    Examples:
        >>> middle_permutations(4).tolist()
        [[0, 1, 2, 3], [0, 2, 1, 3]]
    """
    if not 2 <= n <= MAX_CLIPS:
        raise OrderingInputError(f"number of clips must be in [2, {MAX_CLIPS}], got {n}")
    return _middle_permutations_cpu(int(n)).to(device)


def _check_scores(scores: Any, log_scores: bool) -> torch.Tensor:
    """Validate ``[B, N, N]`` real scores; return the float matrix to sum (log-transformed if asked)."""
    s = scores if torch.is_tensor(scores) else torch.as_tensor(scores)
    if s.is_complex() or s.dtype == torch.bool:
        raise OrderingInputError(f"scores must be real numbers, got dtype {s.dtype}")
    if s.ndim != 3 or s.shape[1] != s.shape[2]:
        raise OrderingInputError(f"scores must have shape [B, N, N], got {tuple(s.shape)}")
    if s.shape[0] == 0:
        raise OrderingInputError("scores is empty (B = 0)")
    n = s.shape[1]
    if not 2 <= n <= MAX_CLIPS:
        raise OrderingInputError(
            f"scores has N={n} clips; the exact solver handles 2 <= N <= {MAX_CLIPS} (T <= {MAX_CLIPS - 1})"
        )
    if not s.is_floating_point():
        s = s.to(torch.get_default_dtype())
    if not all_finite(s):
        raise OrderingInputError("scores contains NaN or infinite values")
    if log_scores:
        if (s < 0).any():
            raise OrderingInputError("log_scores=True needs non-negative scores (probabilities)")
        s = torch.log(s)  # log 0 = -inf: a forbidden transition
    return s


def path_score(scores: Any, perm: torch.Tensor, log_scores: bool = False) -> torch.Tensor:
    """The score ``Σ_k S[b, perm[b, k], perm[b, k+1]]`` of each ordering, shape ``[B]``.

    Examples:
        >>> R = torch.arange(9.).reshape(1, 3, 3)   # R[i, j] = 3 i + j
        >>> path_score(R, torch.tensor([[0, 1, 2]])).tolist()   # R[0,1] + R[1,2] = 1 + 5
        [6.0]
    """
    s = _check_scores(scores, log_scores)
    perm = torch.as_tensor(perm, device=s.device).long()
    if perm.shape != s.shape[:2]:
        raise OrderingInputError(f"perm must have shape {tuple(s.shape[:2])}, got {tuple(perm.shape)}")
    b = torch.arange(s.shape[0], device=s.device)[:, None]
    return s[b, perm[:, :-1], perm[:, 1:]].sum(dim=1)


def exact_ordering(
    scores: Any,
    log_scores: bool = False,
    return_scores: bool = False,
    chunk_size: int | None = None,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """The best ordering with fixed first (0) and last (N-1) clip, by exhaustive enumeration.

    Args:
        scores: ``[B, N, N]`` real tensor (or array-like), ``2 <= N <= MAX_CLIPS``.
        log_scores: maximise ``Σ log scores`` (the product) instead of ``Σ scores``.
        return_scores: also return the best path score ``[B]``.
        chunk_size: batch elements scored at once (default: about ``4M / (N-2)!``).

    Returns:
        ``perm [B, N]`` int64 on the device of ``scores`` (and ``best [B]`` if ``return_scores``).

    Examples:
        >>> import torch
        >>> R = torch.zeros(2, 5, 5)
        >>> R[0, 0, 3] = R[0, 3, 1] = R[0, 1, 2] = R[0, 2, 4] = 1.0
        >>> perm, best = exact_ordering(R, return_scores=True)
        >>> perm.tolist(), best.tolist()     # batch element 1 is all ties: the first order wins
        ([[0, 3, 1, 2, 4], [0, 1, 2, 3, 4]], [4.0, 0.0])
    """
    s = _check_scores(scores, log_scores)
    bsz, n = s.shape[:2]
    perms = middle_permutations(n, device=s.device)  # [P, N]
    n_orders = perms.shape[0]
    inc = _edge_incidence_cpu(n).to(device=s.device, dtype=s.dtype)  # [N*N, P]
    if chunk_size is None:
        chunk_size = max(1, _CHUNK_ELEMENTS // n_orders)
    elif int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    forbidden = torch.isneginf(s)  # only after log_scores: log 0
    any_forbidden = bool(forbidden.any())
    flat = s.masked_fill(forbidden, 0.0).reshape(bsz, n * n)
    flat_forbidden = forbidden.to(s.dtype).reshape(bsz, n * n)
    best_idx = torch.empty(bsz, dtype=torch.long, device=s.device)
    best_val = torch.empty(bsz, dtype=s.dtype, device=s.device)
    for start in range(0, bsz, int(chunk_size)):
        stop = start + int(chunk_size)
        total = flat[start:stop] @ inc  # [b, P] path scores
        if any_forbidden:
            total = total.masked_fill((flat_forbidden[start:stop] @ inc) > 0, -math.inf)
        val, idx = total.max(dim=1)
        best_val[start : start + len(val)] = val
        best_idx[start : start + len(idx)] = idx
    perm = perms[best_idx]
    return (perm, best_val) if return_scores else perm


def greedy_ordering(scores: Any) -> torch.Tensor:
    """Greedy ordering: from clip 0, repeatedly go to the best unvisited middle clip; end at clip N-1.

    Ties go to the lowest clip index. Vectorised over the batch (a loop over the N-2 steps only).

    Examples:
        >>> import torch
        >>> R = torch.tensor([[[0., 1., 5., 0.],
        ...                    [0., 0., 0., 5.],
        ...                    [0., 5., 0., 1.],
        ...                    [0., 0., 0., 0.]]])
        >>> greedy_ordering(R).tolist()
        [[0, 2, 1, 3]]
        >>> R2 = torch.tensor([[[0., 3., 2., 0.],      # greedy takes 0 -> 1 (3) and is stuck
        ...                     [0., 0., 0., 0.],      # with 1 -> 2 (0) and 2 -> 3 (0) = 3,
        ...                     [0., 9., 0., 0.],      # the optimum is 0 -> 2 -> 1 -> 3 = 2 + 9 + 0
        ...                     [0., 0., 0., 0.]]])
        >>> greedy_ordering(R2).tolist(), exact_ordering(R2).tolist()
        ([[0, 1, 2, 3]], [[0, 2, 1, 3]])
    """
    s = _check_scores(scores, log_scores=False)
    bsz, n = s.shape[:2]
    rows = torch.arange(bsz, device=s.device)
    perm = torch.empty(bsz, n, dtype=torch.long, device=s.device)
    perm[:, 0], perm[:, -1] = 0, n - 1
    visited = torch.zeros(bsz, n, dtype=torch.bool, device=s.device)
    visited[:, 0] = visited[:, -1] = True
    current = torch.zeros(bsz, dtype=torch.long, device=s.device)
    for k in range(1, n - 1):
        row = s[rows, current].masked_fill(visited, -math.inf)  # scores are finite: a free clip wins
        current = row.argmax(dim=1)
        perm[:, k] = current
        visited[rows, current] = True
    return perm
