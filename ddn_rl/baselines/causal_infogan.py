"""Causal InfoGAN: a GAN over consecutive clip pairs whose codes follow a latent transition model.

Causal InfoGAN (Kurutach et al., NeurIPS 2018) learns a low-dimensional planning space: a code ``s``
is drawn from a prior, the next code from a learned transition ``s' ~ T(s' | s)``, and a generator turns
``(s, s')`` plus shared noise ``z`` into a pair of consecutive observations ``(G(s, z), G(s', z))``. A
discriminator ``D`` tells real consecutive pairs from generated ones, and a posterior ``Q(s | o)``
recovers the codes from generated observations (the InfoGAN mutual-information bound), so that the
transition in code space explains how consecutive observations differ. Here the observations are clip
features (standardised with training statistics, collected by ``fit``) and real pairs are the
consecutive walkthrough clips of the training windows (``model.pairs_per_window`` random ones per window
and step; 0 = all ``T``).

- prior ``s ~ N(0, I)`` of ``model.code_dim`` dims; ``T(s' | s) = N(s + μ(s), diag σ(s)²)`` (MLP,
  σ ≥ ``model.min_std``), sampled with the reparameterisation trick so T is trained through G and D;
- ``G(s, z)`` an MLP, the same ``z`` for both observations of a pair;
- ``Q(s | o) = N(m(o), diag v(o))``, trained (with G and T) to maximise ``log Q`` of the codes that
  generated each observation (``loss_mutual_information``, weight ``model.mi_weight``);
- non-saturating GAN losses. One optimiser can minimise the sum of the ``loss_*`` entries because each
  player's loss only reaches its own parameters: the discriminator loss sees detached fakes, and the
  generator loss calls ``D`` with detached parameters (``torch.func.functional_call``).

Walkthrough planning in its latent space: every clip is encoded with ``Q``'s mean, ``R_ij = log T(s_j |
s_i)`` and the exact best path with fixed ends (:func:`ddn_rl.planners.ordering.exact_ordering`). Not a
procedure planner (``plan`` raises ``NotImplementedError``).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> m = CausalInfoGANSystem(obs_dim=6, num_actions=4, horizon=3, config={"code_dim": 2, "noise_dim": 2, "hidden_dim": 8})
    >>> batch = TensorDict({"observation": torch.randn(2, 3, 6), ("next", "observation"): torch.randn(2, 3, 6)}, [2, 3])
    >>> sorted(k for k in m.loss(batch).keys() if k.startswith("loss_"))
    ['loss_discriminator', 'loss_generator', 'loss_mutual_information']
    >>> perm = m.order(torch.randn(5, 4, 6))
    >>> perm[:, 0].tolist(), perm[:, -1].tolist()
    ([0, 0, 0, 0, 0], [3, 3, 3, 3, 3])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import nn
from torch.func import functional_call

from ddn_rl.baselines.common import FeatureStandardizer, check_clips, require_positive, resolve_config, window_clips
from ddn_rl.modules import mlp
from ddn_rl.systems.base import PlanningSystem, register_system
from ddn_rl.utils.indexing import take_steps

__all__ = ["CausalInfoGANSystem", "gaussian_log_prob"]


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """``log N(x; mean, diag exp(log_std)²)`` summed over the last dimension.

    Examples:
        >>> round(gaussian_log_prob(torch.zeros(1, 1), torch.zeros(1, 1), torch.zeros(1, 1)).item(), 4)
        -0.9189
    """
    return (-0.5 * ((x - mean) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


class _GaussianHead(nn.Module):
    """MLP -> (mean, log_std) with ``std >= min_std``."""

    def __init__(self, in_dim: int, hidden: list[int], out_dim: int, activation: str, min_std: float, residual: bool = False):
        super().__init__()
        self.net = mlp(in_dim, hidden, 2 * out_dim, activation)
        self.out_dim = out_dim
        self.min_std = min_std
        self.residual = residual

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, raw = self.net(x).split(self.out_dim, dim=-1)
        if self.residual:
            mean = x + mean
        std = self.min_std + nn.functional.softplus(raw)
        return mean, std.log()


@dataclass
class CausalInfoGANConfig:
    """The ``model`` section of ``model=causal_infogan`` (a structured config: keys and types checked, ``model.<key>``)."""

    code_dim: int = 8  # dimension of the planning code s
    noise_dim: int = 16  # generator noise z, shared by the two observations of a pair
    hidden_dim: int = 128
    layers: int = 2  # linear layers of each network
    activation: str = "leaky_relu"
    mi_weight: float = 1.0
    min_std: float = 0.05  # floor of the transition's and the posterior's std
    standardize: bool = True
    pairs_per_window: int = 1  # real pairs drawn per window and step (0: all T); the cost is in D over 2·D inputs
    # discriminator stabilisers (on 6400-d feature pairs an unconstrained D wins within an epoch)
    spectral_norm: bool = True  # spectral normalisation of D's linear layers
    instance_noise: float = 0.0  # std of Gaussian noise added to D's real and fake inputs (standardised units)
    label_smoothing: float = 0.0  # one-sided: real pairs are labelled 1 - label_smoothing
    # G's output = MLP(s, z) + a learned per-dimension Gaussian residual: the low-rank MLP output
    # alone lies in a <= hidden_dim subspace of the D-dim features, which D separates trivially
    generator_noise: bool = True


@register_system("causal_infogan")
class CausalInfoGANSystem(PlanningSystem):
    """GAN over consecutive clip pairs with a latent transition model; orders clips by ``log T``."""

    trainable = True
    supports_walkthrough = True
    supports_planning = False

    def __init__(self, obs_dim: int, num_actions: int, horizon: int, config=None):
        super().__init__(obs_dim, num_actions, horizon, config)
        cfg = self.cfg = resolve_config(self.system_name, self.config, CausalInfoGANConfig)
        self.config = dict(self.cfg)  # resolved: what a checkpoint stores to rebuild it
        require_positive(cfg, "code_dim", "noise_dim", "hidden_dim", "layers", "min_std")
        if cfg["pairs_per_window"] < 0:
            raise ValueError(f"model.pairs_per_window: must be >= 0, got {cfg['pairs_per_window']}")
        if cfg["mi_weight"] < 0:
            raise ValueError(f"model.mi_weight: must be >= 0, got {cfg['mi_weight']}")
        hid = [cfg["hidden_dim"]] * (cfg["layers"] - 1)
        act, c = cfg["activation"], cfg["code_dim"]
        self.standardizer = FeatureStandardizer(obs_dim)
        self.transition = _GaussianHead(c, hid, c, act, cfg["min_std"], residual=True)
        self.generator = mlp(c + cfg["noise_dim"], hid, obs_dim, act)
        if cfg["generator_noise"]:
            self.generator_log_std = nn.Parameter(torch.full((obs_dim,), -1.0))
        self.discriminator = mlp(2 * obs_dim, hid, 1, act)
        if cfg["spectral_norm"]:
            for i, layer in enumerate(self.discriminator):
                if isinstance(layer, nn.Linear):
                    self.discriminator[i] = nn.utils.parametrizations.spectral_norm(layer)
        if cfg["instance_noise"] < 0 or not 0 <= cfg["label_smoothing"] < 1:
            raise ValueError("model.instance_noise must be >= 0 and model.label_smoothing in [0, 1)")
        self.posterior = _GaussianHead(obs_dim, hid, c, act, cfg["min_std"])

    @torch.no_grad()
    def fit(self, dataset) -> None:
        """Feature statistics of the training clips (for standardisation)."""
        if not self.cfg["standardize"]:
            return
        self.standardizer.reset()
        for batch in dataset.iter_windows(4096):
            self.standardizer.update(window_clips(batch))
        self.standardizer.finalize()

    def _features(self, clips: torch.Tensor) -> torch.Tensor:
        return self.standardizer(clips) if self.cfg["standardize"] else clips

    def generate_pairs(self, num: int, device=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample ``(s, s', o, o')``: codes from the prior and T, observations from G (shared noise)."""
        c = self.cfg["code_dim"]
        s = torch.randn(num, c, device=device)
        mean, log_std = self.transition(s)
        s_next = mean + log_std.exp() * torch.randn_like(mean)
        z = torch.randn(num, self.cfg["noise_dim"], device=device)
        o = self.generator(torch.cat([s, z], -1))
        o_next = self.generator(torch.cat([s_next, z], -1))
        if self.cfg["generator_noise"]:
            std = self.generator_log_std.clamp(-6.0, 2.0).exp()
            o = o + std * torch.randn_like(o)
            o_next = o_next + std * torch.randn_like(o_next)
        return s, s_next, o, o_next

    def forward(self, batch) -> TensorDict:
        """The loss entries (what the training loop calls, through DDP when distributed)."""
        return self.loss(batch)

    def loss(self, batch) -> TensorDict:
        k, steps = self.cfg["pairs_per_window"], batch.shape[1]
        if 0 < k < steps:  # a random subset of each window's consecutive pairs (a fresh draw every step)
            # pair j is (clip j, clip j + 1) of the walkthrough clips [o_0, o'_0, ..., o'_{T-1}]: only the picked
            # clips are gathered and standardised (elementwise, so the same values as standardising all of them)
            start, after = batch["observation"][:, :1], batch["next", "observation"]
            pick = torch.rand((batch.shape[0], steps), device=after.device).argsort(1)[:, :k]
            second = take_steps(after, pick)
            first = torch.where(pick[..., None] == 0, start, take_steps(after, (pick - 1).clamp_(min=0)))
            pairs = torch.cat([self._features(first), self._features(second)], -1)  # [B, k, 2D]
        else:
            clips = self._features(window_clips(batch))
            pairs = torch.cat([clips[:, :-1], clips[:, 1:]], -1)  # [B, T, 2D]: every consecutive pair
        real = pairs.reshape(-1, 2 * self.obs_dim)
        num = real.shape[0]
        s, s_next, o, o_next = self.generate_pairs(num, device=real.device)
        fake = torch.cat([o, o_next], -1)
        noise = self.cfg["instance_noise"]
        if noise > 0:
            real = real + noise * torch.randn_like(real)
            fake = fake + noise * torch.randn_like(fake)
        bce = nn.functional.binary_cross_entropy_with_logits
        d_real = self.discriminator(real)
        d_fake = self.discriminator(fake.detach())
        loss_d = bce(d_real, torch.full_like(d_real, 1.0 - self.cfg["label_smoothing"])) + bce(d_fake, torch.zeros_like(d_fake))
        frozen = {k: v.detach() for k, v in self.discriminator.named_parameters()}
        g_logits = functional_call(self.discriminator, frozen, (fake,))
        loss_g = bce(g_logits, torch.ones_like(g_logits))
        q_mean, q_log_std = self.posterior(torch.cat([o, o_next], 0))
        loss_mi = -gaussian_log_prob(torch.cat([s, s_next], 0), q_mean, q_log_std).mean()
        return TensorDict(
            {
                "loss_discriminator": loss_d,
                "loss_generator": loss_g,
                "loss_mutual_information": self.cfg["mi_weight"] * loss_mi,
                "discriminator_real_accuracy": (d_real > 0).float().mean().detach(),
                "discriminator_fake_accuracy": (d_fake < 0).float().mean().detach(),
            },
            [],
        )

    def plan(self, td):
        raise NotImplementedError("causal_infogan is a walkthrough baseline; it does not plan action sequences")

    @torch.no_grad()
    def encode(self, clips: torch.Tensor) -> torch.Tensor:
        """Codes ``[..., code_dim]`` of clip features (the posterior mean)."""
        return self.posterior(self._features(clips))[0]

    @torch.no_grad()
    def scores(self, clips: torch.Tensor) -> torch.Tensor:
        """``R [B, N, N]`` = ``log T(s_j | s_i)`` with ``s = Q``'s mean of each clip."""
        check_clips(self, clips)
        codes = self.encode(clips)  # [B, N, c]
        mean, log_std = self.transition(codes)  # from each i
        return gaussian_log_prob(codes[:, None, :, :], mean[:, :, None, :], log_std[:, :, None, :])

    @torch.no_grad()
    def order(self, clips: torch.Tensor) -> torch.Tensor:
        from ddn_rl.planners.ordering import exact_ordering

        return exact_ordering(self.scores(clips))
