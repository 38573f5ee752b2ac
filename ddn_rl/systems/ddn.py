"""DDN, the paper's form and the two ablations as planning systems: ``model=ddn``, ``model=ddn_paper``,
``model=ddn_no_t``, ``model=ddn_no_p``.

One class, :class:`DDNSystem`, holds a :class:`~ddn_rl.modules.DualDynamicsNetwork`, its
:class:`~ddn_rl.objectives.DDNLoss` and a planner from :func:`ddn_rl.planners.build_planner`. The
ablations are the same class registered with one architectural switch fixed:

- ``ddn``: the full model (T and P) with this project's measured defaults (docs/results.md);
- ``ddn_paper``: the full model as the paper states it (Fig. 2c training, distance-only beam ranking);
- ``ddn_no_t``: ``use_forward_dynamics=False``, P alone (a goal-conditioned RNN policy on expert actions);
- ``ddn_no_p``: ``use_conjugate_dynamics=False``, T alone (its latent space collapses, as the paper reports).

Config keys (``ddn_rl/conf/model/<name>.yaml``): the structured config :class:`DDNSystemConfig`, every
:class:`~ddn_rl.modules.DDNConfig` field, ``loss`` (:class:`~ddn_rl.objectives.DDNLossConfig`) and
``planner`` (checked by ``build_planner(LatentPlanningEnv(ddn, horizon), **planner)`` against the planner
type's config).
Unknown keys and values of the wrong type raise an error that names them.

Only the network's weights are in :meth:`state_dict` (the loss and the planners share its modules and
own no parameters).

Examples:
    >>> import torch
    >>> from ddn_rl.systems import build_system
    >>> system = build_system("ddn_no_p", obs_dim=6, num_actions=4, horizon=2,
    ...                       config={"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8})
    >>> system.ddn.conjugate_dynamics is None, sorted(system.state_dict())[0]
    (True, 'ddn.action_decoder.net.0.bias')
    >>> build_system("ddn", obs_dim=6, num_actions=4, horizon=2, config={"latent_dims": 8})
    Traceback (most recent call last):
    ...
    ddn_rl.utils.config.ConfigError: model.latent_dims: unknown key; known keys are ['activation', ...]
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

import torch

from ddn_rl.modules.ddn import DDNConfig, DualDynamicsNetwork
from ddn_rl.objectives.ddn import DDNLossConfig
from ddn_rl.systems.base import PlanningSystem, register_system
from ddn_rl.utils.config import build_config, config_dict


@dataclass
class DDNSystemConfig(DDNConfig):
    """A DDN system's ``model`` section: the architecture, ``loss`` and ``planner`` (the planner's options,
    kept as given: ``type`` chooses which structured config checks them)."""

    loss: DDNLossConfig = field(default_factory=DDNLossConfig)
    planner: dict[str, Any] = field(default_factory=dict)
    #: the K plans for the probabilistic metrics: 0 = the planner's top-K (weighted by their scores),
    #: K > 0 = K plans sampled from P (:func:`~ddn_rl.planners.sampling.sample_plans`, each weighing 1/K)
    plan_samples: int = 0
    sample_temperature: float = 1.0
    sample_seed: int = 0  # the sampler's generator, seeded once per system and device


@register_system("ddn")
class DDNSystem(PlanningSystem):
    """Dual Dynamics Network: f, g, h, T, P; trained by ``DDNLoss``; plans with the beam planner."""

    trainable = True
    supports_walkthrough = True
    #: architecture switches that this registration fixes (the ablations)
    fixed: ClassVar[dict[str, Any]] = {}

    def __init__(self, obs_dim: int, num_actions: int, horizon: int, config: Mapping[str, Any] | None = None):
        super().__init__(obs_dim, num_actions, horizon, config)
        from ddn_rl.objectives.ddn import DDNLoss

        cfg = build_config(DDNSystemConfig, {"name": self.system_name, **self.config}, "model")
        if cfg.name != self.system_name:
            raise ValueError(f"model.name: {cfg.name!r} does not match the system {self.system_name!r}")
        for key, value in self.fixed.items():
            if key in self.config and getattr(cfg, key) != value:
                raise ValueError(
                    f"model.{key}: the {self.system_name} system fixes it to {value!r} (got {getattr(cfg, key)!r}); "
                    f"use model=ddn to change it"
                )
            setattr(cfg, key, value)
        arch = DDNConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(DDNConfig)})
        self.ddn = DualDynamicsNetwork(obs_dim, num_actions, arch)
        objective = DDNLoss(self.ddn, **config_dict(cfg.loss))
        # not registered as submodules: they share the network's parameters and own none
        self.__dict__["objective"] = objective
        self.__dict__["_planners"] = {}
        self.__dict__["_walkthrough"] = None
        if isinstance(cfg.sample_temperature, bool) or not cfg.sample_temperature > 0:
            raise ValueError(f"model.sample_temperature: must be > 0, got {cfg.sample_temperature!r}")
        self.__dict__["_sample_generators"] = {}
        arch_dict = arch.to_dict()
        arch_dict.pop("name")
        self.config = {**arch_dict, "loss": objective.options(), "planner": dict(cfg.planner), "plan_samples": 0,
                       "sample_temperature": float(cfg.sample_temperature), "sample_seed": int(cfg.sample_seed)}
        self.set_plan_samples(cfg.plan_samples)
        self.planner()  # built now so that a bad model.planner key fails at construction

    # training --------------------------------------------------------------------------------
    def loss(self, batch):
        """The :class:`~ddn_rl.objectives.DDNLoss` entries of a ``[B, T]`` window batch."""
        return self.objective(batch)

    def forward(self, batch):
        return self.loss(batch)

    def calibrate(self, data, batch_size: int = 1024):
        """Measure T's goal variance on ``data`` (validation windows) for the likelihood plan score.

        Called by the training loop before each validation; the result is saved with the weights.
        Returns the variances per step to go, or None for a model without T. Windows of several
        lengths (``data.by_horizon``) are measured on the longest length's windows, which give ``σ²_r``
        for every ``r`` a shorter plan needs.
        """
        if self.ddn.forward_dynamics is None:
            return None
        from ddn_rl.planners.calibration import calibrate_goal_variance

        by_horizon = getattr(data, "by_horizon", None)
        if by_horizon is not None:
            data = by_horizon[max(by_horizon)]

        return calibrate_goal_variance(self.ddn, data.iter_windows(batch_size))

    # planning --------------------------------------------------------------------------------
    def planner(self, horizon: int | None = None):
        """The planner for ``horizon`` (default: the system's), built by ``build_planner`` over a
        :class:`~ddn_rl.envs.LatentPlanningEnv` of the network, once per horizon and device (the env's
        specs live on the device the network was on when it was built)."""
        horizon = self.horizon if horizon is None else int(horizon)
        planners = self.__dict__["_planners"]
        key = (horizon, str(self.device))
        if key not in planners:
            from ddn_rl.envs import LatentPlanningEnv
            from ddn_rl.planners import build_planner

            planners[key] = build_planner(LatentPlanningEnv(self.ddn, horizon), **self.config["planner"])
        return planners[key]

    def set_planner(self, options: Mapping[str, Any], prefix: str = "model.planner") -> dict:
        """Plan from now on with ``model.planner`` updated by ``options`` (e.g. ``{"type": "queue"}``,
        ``{"prior_weight": 1.0}``); the weights are untouched. Bad options raise naming the key, and
        leave the planner as it was. Returns the new planner options.

        Examples:
            >>> system = DDNSystem(8, 4, 3, {"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8})
            >>> system.set_planner({"type": "queue", "beam_width": 5})["type"]
            'queue'
        """
        from ddn_rl.envs import LatentPlanningEnv
        from ddn_rl.planners import build_planner
        from ddn_rl.planners.factory import PLANNERS, planner_options

        from omegaconf import DictConfig, OmegaConf

        options = OmegaConf.to_container(options, resolve=True) if isinstance(options, DictConfig) else dict(options)
        merged = {**self.config["planner"], **options}
        kind = merged.get("type", "beam")
        if kind in PLANNERS:  # options the new type does not take (e.g. the beam's chunk_size) do not carry over
            known = planner_options(kind)
            merged = {k: v for k, v in merged.items() if k in known or k in options}
        build_planner(LatentPlanningEnv(self.ddn, self.horizon), prefix=prefix, **merged)  # validates before anything changes
        self.config = {**self.config, "planner": merged}
        self.__dict__["_planners"] = {}
        return merged

    def plan(self, td):
        """Plan ``td`` ([B] with ``observation``, ``goal_observation``): adds ``plan`` [B, T] and friends."""
        self.check_inputs(td)
        horizon = self.horizon
        if "horizon" in td.keys():
            values = torch.as_tensor(td.get("horizon")).unique()
            if values.numel() != 1:
                raise ValueError(f"td['horizon'] must hold a single horizon, got {values.tolist()}")
            horizon = int(values.item())
        was_training = self.training
        self.eval()
        try:
            with torch.no_grad():
                td = self.planner(horizon).plan(td)
                if self.config["plan_samples"]:
                    self._sample_plans(td, horizon)
                return td
        finally:
            self.train(was_training)

    def set_plan_samples(self, plan_samples: int, prefix: str = "model.plan_samples") -> None:
        """Return K = ``plan_samples`` plans sampled from P from now on (0: the planner's top K); the weights are untouched."""
        if isinstance(plan_samples, bool) or not isinstance(plan_samples, int) or plan_samples < 0:
            raise ValueError(f"{prefix}: must be an integer >= 0, got {plan_samples!r}")
        if plan_samples and self.ddn.conjugate_dynamics is None:
            raise ValueError(f"{prefix}: {self.system_name} has no action prior P to sample plans from; use 0")
        self.config = {**self.config, "plan_samples": plan_samples}
        self.__dict__["_sample_generators"] = {}  # a new setting starts from the seed again

    def _sample_plans(self, td, horizon: int) -> None:
        """Replace the planner's top-K ``plans`` by ``model.plan_samples`` plans drawn from P (weights 1/K)."""
        from ddn_rl.planners.sampling import sample_plans

        generators = self.__dict__["_sample_generators"]
        device = self.device
        if str(device) not in generators:
            generators[str(device)] = torch.Generator(device=device).manual_seed(self.config["sample_seed"])
        flat = td.reshape(-1)
        start = flat["plan_states"][:, 0]  # x_0, as the planner encoded it
        goal = flat["goal_state"] if "goal_state" in flat.keys() else self.ddn.encode(flat["goal_observation"])
        plans, log_prob = sample_plans(self.ddn, start, goal, horizon, self.config["plan_samples"],
                                       self.config["sample_temperature"], generators[str(device)])
        shape = td.batch_size
        k = plans.shape[1]
        td.set("plans", plans.reshape(*shape, k, horizon))
        td.set("plans_score", log_prob.reshape(*shape, k))  # Σ log P of each sample
        td.set("plans_weight", torch.full_like(log_prob, 1.0 / k).reshape(*shape, k))

    def order(self, clips: torch.Tensor) -> torch.Tensor:
        """Walkthrough planning (Algorithm 2): ``clips [B, N, D] -> permutation [B, N]``."""
        if clips.ndim != 3 or clips.shape[-1] != self.obs_dim:
            raise ValueError(f"clips must be [B, N, {self.obs_dim}], got {tuple(clips.shape)}")
        if self.__dict__["_walkthrough"] is None:
            from ddn_rl.planners import WalkthroughPlanner

            self.__dict__["_walkthrough"] = WalkthroughPlanner(self.ddn)
        was_training = self.training
        self.eval()
        try:
            with torch.no_grad():
                return self.__dict__["_walkthrough"].order(clips)
        finally:
            self.train(was_training)


@register_system("ddn_paper")
class DDNPaper(DDNSystem):
    """DDN as the paper states it: Fig. 2c training (P's predicted states and actions through T) and
    beams ranked by the distance to the goal alone (``ddn_rl/conf/model/ddn_paper.yaml``); its own row
    beside the default ``ddn`` in every table."""


@register_system("ddn_no_t")
class DDNWithoutForwardDynamics(DDNSystem):
    """The "w/o T" ablation: P alone, a goal-conditioned RNN policy trained on expert actions."""

    fixed = {"use_forward_dynamics": False}


@register_system("ddn_no_p")
class DDNWithoutConjugateDynamics(DDNSystem):
    """The "w/o P" ablation: T alone (its latent space collapses without P's cross-entropy)."""

    fixed = {"use_conjugate_dynamics": False}
