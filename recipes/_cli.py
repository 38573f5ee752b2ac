"""What the recipes' ``main`` functions share: bad input as one line on stderr and exit status 2."""

from __future__ import annotations

import logging
import sys


def run_or_exit(run, cfg, logger: logging.Logger):
    """``run(cfg)``; bad input (a ``ValueError``, a missing file, a logger that cannot start) is
    reported as one line on stderr and exit status 2 instead of a traceback."""
    from ddn_rl.training.logging import LoggerSetupError

    try:
        return run(cfg)
    except (ValueError, FileNotFoundError, LoggerSetupError) as err:
        logger.error("%s", err)
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
