"""The annotations a :class:`~ddn_rl.data.curation.CurationConfig` asks for: CrossTask, COIN or NIV.

It sits above the three parsers (:mod:`~ddn_rl.data.annotations`, :mod:`~ddn_rl.data.coin`,
:mod:`~ddn_rl.data.niv`), so that none of them imports another's module.

Examples:
    >>> from ddn_rl.data.curation import CurationConfig
    >>> load_release(CurationConfig()).dataset, len(load_release(CurationConfig()).tasks)
    ('crosstask', 18)
"""

from __future__ import annotations

from .annotations import AnnotatedRelease, CrossTaskRelease, load_crosstask

__all__ = ["load_release"]


def load_release(config) -> CrossTaskRelease | AnnotatedRelease:
    """The parsed annotations of ``config.dataset`` from ``config.annotations_root`` (splits from ``split_root``)."""
    if config.dataset == "coin":
        from .coin import load_coin

        return load_coin(config.annotations_root, config.split_root)
    if config.dataset == "niv":
        from .niv import load_niv

        return load_niv(config.annotations_root, config.split_root)
    return load_crosstask(config.annotations_root)
