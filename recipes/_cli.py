"""What the recipes' ``main`` functions share: bad input as one line on stderr and exit status 2."""

from __future__ import annotations

import logging
import sys


def run_or_exit(run, cfg, logger: logging.Logger):
    """``run(cfg)``; bad input (a ``ValueError``: the project's ConfigError, AnnotationError, FeatureError,
    CheckpointError, RunDirError ...; a missing file; a damaged cache entry; a full disk or another
    ``OSError`` naming its file; a logger that cannot start) is reported as one line on stderr and exit
    status 2 instead of a traceback."""
    from ddn_rl.data.cache import CacheIntegrityError
    from ddn_rl.training.logging import LoggerSetupError

    try:
        return run(cfg)
    except (ValueError, OSError, CacheIntegrityError, LoggerSetupError) as err:
        logger.error("%s", err)
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
