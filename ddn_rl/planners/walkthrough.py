"""Walkthrough planning (DDN Algorithm 2): order the clips of a window with T and P.

For the clips ``o_0 … o_{N-1}`` of one window (start, the ``N-2`` intermediate observations, goal,
in unknown order except the first and the last), with ``x_i = f(o_i)``:

    R_ij = Σ_a T(x_j | x_i, g(a)) · P(a | x_i)

where ``T(x_j | x_i, g(a))`` is the Gaussian likelihood of ``x_j`` under T's prediction (unit
variance, or T's learned variance) and ``P(a | x_i)`` is the prior with the conditioning it has
when nothing else is known about clip ``i``: the **last clip as the goal** (``x_g = x_{N-1}``), the
**start token as the previous action**, and a fresh (zero) recurrent state. The sum is computed
in log space, ``log R_ij = logsumexp_a [log N(x_j; T(x_i, g(a)), σ²) + log P(a | x_i)]``, because the
128-d Gaussian densities underflow float32. The ordering maximises the path's
``Σ_k log R_{π_k π_{k+1}}`` — the product of its transition scores — over all orders with the first
and last clip fixed, exactly, with :func:`ddn_rl.planners.ordering.exact_ordering`
(``(N-2)!`` orders: N ≤ 9, i.e. T ≤ 8, is the intended range).

Ablations: ``no_p`` (w/o P) uses the uniform ``P(a) = 1/A``; ``no_t`` (w/o T) has no dynamics,
so it uses the identity T of the latent env (``x_{t+1} = x_t``), under which P cancels out and
``log R_ij = log N(x_j; x_i, I)``: the order chains clips by latent proximity.

Everything is vectorised over the batch, all ``(i, j)`` pairs and all actions (blocks of
``chunk_size`` windows bound memory at ``chunk_size · N · A · L`` floats).

Examples:
    >>> import torch
    >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
    >>> ddn = DualDynamicsNetwork(16, 5, DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8))
    >>> walk = WalkthroughPlanner(ddn)
    >>> clips = torch.randn(3, 5, 16)
    >>> walk.scores(clips).shape
    torch.Size([3, 5, 5])
    >>> perm = walk.order(clips)
    >>> perm[:, 0].tolist(), perm[:, -1].tolist(), sorted(perm[0].tolist())
    ([0, 0, 0], [4, 4, 4], [0, 1, 2, 3, 4])
"""

from __future__ import annotations

import math

import torch

from ddn_rl.planners.ordering import exact_ordering
from ddn_rl.planners.search import LatentSearch, PlanningInputError, positive_int, resolve_mode
from ddn_rl.utils.finite import all_finite

__all__ = ["WalkthroughPlanner", "MAX_WALKTHROUGH_CLIPS"]

#: the largest number of clips the exact ordering is meant for (T = 8)
MAX_WALKTHROUGH_CLIPS = 9


class WalkthroughPlanner:
    """Algorithm 2 for one DDN (module docstring): ``scores(clips)`` and ``order(clips)``.

    Args:
        ddn: a :class:`~ddn_rl.modules.DualDynamicsNetwork`.
        mode: ``"ddn"``, ``"no_t"`` or ``"no_p"`` (default: what the model has).
        chunk_size: windows scored together.
    """

    def __init__(self, ddn, mode: str | None = None, chunk_size: int = 64):
        self.ddn = ddn
        self.mode = resolve_mode(ddn, mode)
        self.chunk_size = positive_int("chunk_size", chunk_size)
        self._search = LatentSearch(ddn, mode=self.mode)

    def _check(self, clips: torch.Tensor) -> torch.Tensor:
        if not torch.is_tensor(clips) or clips.ndim != 3:
            shape = tuple(clips.shape) if torch.is_tensor(clips) else type(clips).__name__
            raise PlanningInputError(f"clips must be a [B, N, D] tensor, got {shape}")
        b, n, d = clips.shape
        if b == 0:
            raise PlanningInputError("clips is empty (B = 0)")
        if not 2 <= n <= MAX_WALKTHROUGH_CLIPS:
            raise PlanningInputError(f"walkthrough planning orders 2 to {MAX_WALKTHROUGH_CLIPS} clips, got N = {n}")
        if d != self.ddn.obs_dim:
            raise PlanningInputError(f"clips have width {d}, but the model was built for observation width {self.ddn.obs_dim}")
        if not clips.is_floating_point():
            raise PlanningInputError(f"clips must be floating point, got {clips.dtype}")
        if not all_finite(clips):
            raise PlanningInputError("clips contain NaN or inf values")
        return clips.to(next(self.ddn.parameters()).device)

    def scores(self, clips: torch.Tensor) -> torch.Tensor:
        """``log R [B, N, N]``: ``log R[b, i, j]`` scores clip ``j`` right after clip ``i``."""
        clips = self._check(clips)
        with torch.no_grad():
            blocks = [self._log_scores(clips[i : i + self.chunk_size]) for i in range(0, clips.shape[0], self.chunk_size)]
        return torch.cat(blocks)

    def order(self, clips: torch.Tensor) -> torch.Tensor:
        """``perm [B, N]`` with ``perm[:, 0] == 0`` and ``perm[:, -1] == N - 1`` maximising ``Σ log R``."""
        return exact_ordering(self.scores(clips))  # the scores are log R: maximise their sum

    def _log_scores(self, clips: torch.Tensor) -> torch.Tensor:
        ddn = self.ddn
        b, n, _ = clips.shape
        x = ddn.encode(clips)  # [b, N, L]
        latent = x.shape[-1]
        log_norm = 0.5 * latent * math.log(2 * math.pi)
        if self.mode == "no_t":
            sq = torch.cdist(x, x).square()  # [b, N(i), N(j)]
            return -0.5 * sq - log_norm
        prev = torch.full((b, n), ddn.start_token, dtype=torch.long, device=x.device)
        search = self._search
        log_prior, _ = search.log_prior(search.context(), x, prev, x[:, -1:], None)  # [b, N, A] (uniform for no_p)
        num = ddn.num_actions
        emb = ddn.action_embedding.all_actions()  # [A, L_a]
        pred = ddn.forward_dynamics(
            x[:, :, None].expand(b, n, num, latent), emb.expand(b, n, num, emb.shape[-1])
        )  # mean (and log-variance) [b, N, A, L]
        mean = pred.mean.reshape(b, n * num, latent)
        xt = x.transpose(1, 2)  # [b, L, N(j)]
        if pred.log_var is None:
            sq = mean.square().sum(-1, keepdim=True) - 2 * mean @ xt + x.square().sum(-1)[:, None]
            log_lik = -0.5 * sq - log_norm
        else:
            inv = torch.exp(-pred.log_var).reshape(b, n * num, latent)
            quad = inv @ xt.square() - 2 * (mean * inv) @ xt + (mean.square() * inv).sum(-1, keepdim=True)
            log_lik = -0.5 * (quad + pred.log_var.reshape(b, n * num, latent).sum(-1, keepdim=True)) - log_norm
        log_lik = log_lik.reshape(b, n, num, n)  # [b, N(i), A, N(j)]
        return torch.logsumexp(log_lik + log_prior[..., None], dim=2)
