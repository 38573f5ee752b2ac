"""Training objectives: the DDN loss as a TorchRL ``LossModule``."""

from ddn_rl.objectives.ddn import DDNLoss, DDNLossConfig, latent_statistics

__all__ = ["DDNLoss", "DDNLossConfig", "latent_statistics"]
