"""Model-free metrics: planning (SR, mAcc, mIoU and their named variants), walkthrough ordering,
uncertainty over sampled plans, and bootstrap / over-seed intervals (for the uncertainty metrics,
recomputed on each resample of videos).

Every metric takes predictions and ground truth (integer torch tensors, numpy arrays or lists) and
nothing from a model. See ``docs/metrics.md`` for each definition and who uses which variant.

Examples:
    >>> from ddn_rl.metrics import planning_metrics
    >>> planning_metrics([[1, 2, 3]], [[3, 2, 1]])["miou/bitwise"]
    0.5
"""

from ddn_rl.metrics.bootstrap import (
    aggregate_over_seeds,
    bootstrap_interval,
    bootstrap_metrics,
    seed_resample_interval,
    seed_video_interval,
)
from ddn_rl.metrics.planning import (
    PER_SAMPLE_METRIC_KEYS,
    PLANNING_METRIC_KEYS,
    MetricInputError,
    accuracy_by_step,
    first_step_accuracy,
    last_step_accuracy,
    mean_accuracy,
    miou,
    per_sample_metrics,
    planning_metric,
    planning_metrics,
    success_rate,
)
from ddn_rl.metrics.uncertainty import (
    kl_divergence,
    mode_precision,
    mode_recall,
    negative_log_likelihood,
    uncertainty_metrics,
)
from ddn_rl.metrics.uncertainty_bootstrap import uncertainty_intervals, uncertainty_resamples
from ddn_rl.metrics.walkthrough import hamming_distance, pairwise_accuracy, walkthrough_metrics

__all__ = [
    "MetricInputError",
    "PLANNING_METRIC_KEYS",
    "PER_SAMPLE_METRIC_KEYS",
    "success_rate",
    "mean_accuracy",
    "miou",
    "first_step_accuracy",
    "last_step_accuracy",
    "accuracy_by_step",
    "per_sample_metrics",
    "planning_metric",
    "planning_metrics",
    "hamming_distance",
    "pairwise_accuracy",
    "walkthrough_metrics",
    "mode_precision",
    "mode_recall",
    "kl_divergence",
    "negative_log_likelihood",
    "uncertainty_metrics",
    "bootstrap_interval",
    "bootstrap_metrics",
    "aggregate_over_seeds",
    "seed_video_interval",
    "seed_resample_interval",
    "uncertainty_resamples",
    "uncertainty_intervals",
]
