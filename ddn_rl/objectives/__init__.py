"""Training objectives: the DDN loss as a TorchRL ``LossModule``.

Examples:
    >>> from ddn_rl.objectives import DDNLossConfig
    >>> config = DDNLossConfig()  # the library's defaults; model=ddn's are in ddn_rl/conf/model/ddn.yaml
    >>> config.alpha, config.action_input, config.goal_contrast_weight
    (0.001, 'hard', 0.0)
"""

from ddn_rl.objectives.ddn import DDNLoss, DDNLossConfig, latent_statistics

__all__ = ["DDNLoss", "DDNLossConfig", "latent_statistics"]
