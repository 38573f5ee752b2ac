"""The feature source a :class:`~ddn_rl.data.curation.CurationConfig` asks for: real ``.npy`` features,
the S3D ``processed_data`` files, the stand-in renderer (v1) or its second version (v2).

It sits above :mod:`~ddn_rl.data.features` and the two renderers (which import ``features`` for the
base class and the feature layout), so that ``features`` imports neither of them.

Examples:
    >>> from ddn_rl.data.annotations import load_crosstask
    >>> from ddn_rl.data.curation import CurationConfig
    >>> release = load_crosstask()
    >>> type(make_feature_source(CurationConfig(), release)).__name__
    'StandinFeatureSource'
    >>> type(make_feature_source(CurationConfig(features="standin_v2"), release)).__name__
    'StandinV2FeatureSource'
    >>> make_feature_source(CurationConfig(features="real", features_root="/nonexistent"), release)
    Traceback (most recent call last):
    ...
    ddn_rl.data.features.MissingFeaturesError: /nonexistent/crosstask_features: feature folder not found (expected <root>/crosstask_features/<vid>.npy)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .features import FeatureSource, NpyFeatureSource

if TYPE_CHECKING:
    from .annotations import CrossTaskRelease

__all__ = ["make_feature_source"]


def make_feature_source(config, release: CrossTaskRelease) -> FeatureSource:
    """The feature source a :class:`~ddn_rl.data.curation.CurationConfig` asks for."""
    if config.features == "real":
        return NpyFeatureSource(config.features_root)
    if config.features == "s3d":
        from .s3d import S3DFeatureSource

        return S3DFeatureSource(config.features_root, dim=config.second_dim,
                                task_names={t.id: t.name for t in release.tasks.values()})
    if config.features == "standin_v2":
        from .standin_v2 import StandinV2FeatureSource  # imported when asked for: each renderer is large

        return StandinV2FeatureSource(release.tasks, release.videos, seed=config.standin_seed)
    from .standin import StandinFeatureSource

    return StandinFeatureSource(release.tasks, seed=config.standin_seed)
