"""The diffusion planner (PDPP, Wang et al., "PDPP: Projected Diffusion for Procedure Planning", CVPR 2023).

PDPP plans by denoising the whole plan at once: a 1-D temporal U-Net turns Gaussian noise into the
``T`` one-hot actions of a plan in a few DDIM jumps, with the start and goal observations and the task
class held fixed as conditions at every step; the task class comes from a separate small classifier on
start and goal. Its plans are samples, so it also gives a plan distribution (the probabilistic metrics).

- **Network**: :class:`~ddn_rl.modules.plan_diffusion.PlanDiffusionModel` (the sequence layout, the
  U-Net, the task MLP); observations are standardised with the training statistics (``fit``).
- **Training**: :class:`~ddn_rl.objectives.plan_diffusion.PlanDiffusionLoss`: the U-Net estimates the
  clean one-hot plan from its noised version at a random one of ``diffusion_steps`` (200) steps, weighted
  MSE with ``endpoint_weight`` (10) on the first and last step, conditioned on the *true* task; the task
  classifier by cross-entropy.
- **Planning**: :class:`~ddn_rl.planners.diffusion.DiffusionPlanner`: the predicted task, ``num_samples``
  plans by ``sampling_steps`` (10) DDIM jumps, the most frequent kept as ``plan`` (``selection``), all ``K``
  in ``plans`` with equal scores. Seeded (``seed``; :meth:`reset` restarts the stream).

Any horizon can be planned (``td["horizon"]``); the U-Net is convolutional over the steps, so shorter
plans run as they are, and with ``suffix_prob > 0`` it is also trained on them (closed-loop
replanning, docs/closed_loop.md).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> m = DiffusionSystem(obs_dim=6, num_actions=4, horizon=3,
    ...                     config={"num_tasks": 2, "hidden_dim": 8, "dim_mults": [1], "task_hidden": 8, "num_samples": 4})
    >>> batch = TensorDict({"observation": torch.randn(2, 3, 6), ("next", "observation"): torch.randn(2, 3, 6),
    ...     "goal_observation": torch.randn(2, 3, 6), "action": torch.tensor([[0, 1, 2], [3, 3, 1]]),
    ...     "task": torch.tensor([[0] * 3, [1] * 3])}, [2, 3])
    >>> sorted(m.loss(batch).keys())
    ['denoise_accuracy', 'loss_denoise', 'loss_task', 'task_accuracy']
    >>> q = TensorDict({"observation": torch.randn(5, 6), "goal_observation": torch.randn(5, 6)}, [5])
    >>> out = m.plan(q)
    >>> out["plan"].shape, out["plans"].shape
    (torch.Size([5, 3]), torch.Size([5, 4, 3]))
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict

from ddn_rl.baselines.common import FeatureStandardizer, planning_horizon, require_choice, require_positive, resolve_config, window_clips
from ddn_rl.modules.noise_schedule import SCHEDULES
from ddn_rl.modules.plan_diffusion import PlanDiffusionModel
from ddn_rl.objectives.plan_diffusion import PlanDiffusionLoss
from ddn_rl.planners.diffusion import SELECTIONS, DiffusionPlanner
from ddn_rl.systems.base import PlanningSystem, register_system

__all__ = ["DiffusionConfig", "DiffusionSystem"]

log = logging.getLogger(__name__)


@dataclass
class DiffusionConfig:
    """The ``model`` section of ``model=diffusion`` (a structured config: keys and types checked, ``model.<key>``)."""

    num_tasks: int = 18  # task classes (CrossTask's 18 primary tasks); 0: no task condition
    hidden_dim: int = 128  # U-Net width of the first level (PDPP: 256)
    dim_mults: list[int] = field(default_factory=lambda: [1, 2, 4])  # level widths as multiples of hidden_dim (PDPP: 1, 2, 4)
    kernel_size: int = 3
    diffusion_steps: int = 200  # PDPP: 200
    schedule: str = "cosine"  # cosine (PDPP) | linear
    sampling_steps: int = 10  # DDIM jumps at inference (PDPP: 10)
    ddim_eta: float = 0.0  # DDIM noise: 0 deterministic given the starting noise
    num_samples: int = 10  # plans sampled per query (plans [B, K, T])
    selection: str = "mode"  # mode: the most frequent sampled plan | first: one sample
    endpoint_weight: float = 10.0  # weight of the first and last step in the denoising loss (PDPP: 10)
    task_hidden: int = 256
    task_layers: int = 2
    task_weight: float = 1.0
    activation: str = "relu"  # of the task classifier
    standardize: bool = True  # observations as z-scores of the training statistics
    suffix_prob: float = 0.0  # probability of training a batch on a random suffix of its windows (closed loop)
    seed: int = 0  # sampling stream


@register_system("diffusion")
class DiffusionSystem(PlanningSystem):
    """PDPP-style diffusion planner: temporal U-Net over the plan, task classifier, DDIM sampling."""

    trainable = True

    def __init__(self, obs_dim: int, num_actions: int, horizon: int, config=None):
        super().__init__(obs_dim, num_actions, horizon, config)
        cfg = self.cfg = resolve_config(self.system_name, self.config, DiffusionConfig)
        self.config = dict(self.cfg)  # resolved: what a checkpoint stores to rebuild it
        require_positive(cfg, "hidden_dim", "kernel_size", "diffusion_steps", "sampling_steps", "num_samples", "task_hidden", "task_layers")
        require_choice(cfg, "schedule", set(SCHEDULES))
        require_choice(cfg, "selection", set(SELECTIONS))
        if cfg["num_tasks"] < 0:
            raise ValueError(f"model.num_tasks: must be >= 0, got {cfg['num_tasks']}")
        if cfg["hidden_dim"] % 2:
            raise ValueError(f"model.hidden_dim: must be even, got {cfg['hidden_dim']}")
        if cfg["kernel_size"] % 2 == 0:
            raise ValueError(f"model.kernel_size: must be odd, got {cfg['kernel_size']}")
        if not cfg["dim_mults"] or any(isinstance(m, bool) or not isinstance(m, int) or m < 1 for m in cfg["dim_mults"]):
            raise ValueError(f"model.dim_mults: must be a non-empty list of positive integers, got {cfg['dim_mults']!r}")
        if cfg["sampling_steps"] > cfg["diffusion_steps"]:
            raise ValueError(f"model.sampling_steps: {cfg['sampling_steps']} jumps cannot exceed model.diffusion_steps ({cfg['diffusion_steps']})")
        if not 0.0 <= cfg["ddim_eta"] <= 1.0:
            raise ValueError(f"model.ddim_eta: must be in [0, 1], got {cfg['ddim_eta']}")
        self.model = PlanDiffusionModel(
            obs_dim, num_actions, cfg["num_tasks"], hidden_dim=cfg["hidden_dim"], dim_mults=cfg["dim_mults"],
            kernel_size=cfg["kernel_size"], diffusion_steps=cfg["diffusion_steps"], schedule=cfg["schedule"],
            task_hidden=cfg["task_hidden"], task_layers=cfg["task_layers"], activation=cfg["activation"],
        )
        # not submodules: they share the model's parameters and own none
        self.__dict__["objective"] = PlanDiffusionLoss(
            self.model, endpoint_weight=cfg["endpoint_weight"], task_weight=cfg["task_weight"], suffix_prob=cfg["suffix_prob"]
        )
        self.__dict__["planner"] = DiffusionPlanner(
            self.model, horizon, num_samples=cfg["num_samples"], sampling_steps=cfg["sampling_steps"], eta=cfg["ddim_eta"],
            selection=cfg["selection"], seed=cfg["seed"],
        )

    def train(self, mode: bool = True):
        super().train(mode)
        self.__dict__["objective"].train(mode)  # the suffix draws happen in training mode only
        return self

    def reset(self) -> None:
        """Restart the sampling stream from ``model.seed``."""
        self.planner.reset()

    @torch.no_grad()
    def fit(self, dataset) -> None:
        """Observation statistics of the training windows (start, clips, goal) and a check of the task ids."""
        num_tasks = self.cfg["num_tasks"]
        known = getattr(dataset, "task_ids", None)
        if num_tasks and known is not None and len(known) > num_tasks:
            raise ValueError(f"model.num_tasks: the data have {len(known)} tasks, the model was built for {num_tasks}")
        stats = FeatureStandardizer(self.obs_dim)
        stats.reset()
        top = -1
        for batch in dataset.iter_windows(4096):
            stats.update(window_clips(batch))
            stats.update(batch["goal_observation"][:, 0])
            if num_tasks:
                if "task" not in batch.keys():
                    raise ValueError("diffusion: the training windows have no 'task' entry; set model.num_tasks: 0")
                top = max(top, int(batch["task"].max()))
        if num_tasks and top >= num_tasks:
            raise ValueError(f"model.num_tasks: the data have task id {top}, the model was built for {num_tasks} tasks")
        if self.cfg["standardize"]:
            stats.finalize()
            self.model.set_observation_statistics(stats.mean.to(self.model.obs_mean), stats.std.to(self.model.obs_std))
            log.info("diffusion: observation statistics from the training windows")

    def forward(self, batch) -> TensorDict:
        """The loss entries (what the training loop calls, through DDP when distributed)."""
        return self.loss(batch)

    def loss(self, batch) -> TensorDict:
        return self.objective(batch)

    @torch.no_grad()
    def plan(self, td):
        self.check_inputs(td)
        horizon = planning_horizon(self, td)
        query = TensorDict({"observation": td["observation"], "goal_observation": td["goal_observation"],
                            "horizon": torch.full(td.batch_size, horizon, dtype=torch.long, device=td["observation"].device)},
                           td.batch_size)
        was_training = self.training
        self.eval()
        try:
            out = self.planner(query)
        finally:
            self.train(was_training)
        for key in ("plan", "plans", "plans_score", "plan_task"):
            if key in out.keys():
                td.set(key, out[key])
        return td
