"""``build_planner``: a planner from a ``model.planner`` config mapping.

``type`` picks the planner (``beam``, the batched default, or ``queue``, the paper's form); the
other keys are the planner's constructor options. Unknown keys and bad values raise
:class:`~ddn_rl.planners.PlanningInputError` naming ``model.planner.<key>``.

Examples:
    >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
    >>> ddn = DualDynamicsNetwork(16, 5, DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8))
    >>> type(build_planner(ddn, 3, type="queue", beam_width=4)).__name__
    'QueuePlanner'
    >>> build_planner(ddn, 3, beam_widht=4)
    Traceback (most recent call last):
    ...
    ddn_rl.planners.search.PlanningInputError: model.planner.beam_widht: unknown option for a 'beam' planner; known options are ['beam_width', ...]
"""

from __future__ import annotations

import inspect
from typing import Any

from ddn_rl.planners.beam import BeamPlanner
from ddn_rl.planners.queue import QueuePlanner
from ddn_rl.planners.search import PlanningInputError

__all__ = ["PLANNERS", "build_planner", "planner_options"]

#: planner types by config name
PLANNERS = {"beam": BeamPlanner, "queue": QueuePlanner}
_NOT_OPTIONS = {"self", "ddn", "horizon", "action_key"}


def planner_options(type: str = "beam") -> list[str]:
    """The option names a planner type accepts (its constructor's, plus ``type``)."""
    if type not in PLANNERS:
        raise PlanningInputError(f"model.planner.type: {type!r} is not one of {sorted(PLANNERS)}")
    params = inspect.signature(PLANNERS[type].__init__).parameters
    return sorted({*params} - _NOT_OPTIONS | {"type"})


def build_planner(ddn, horizon: int, type: str = "beam", prefix: str = "model.planner", **options: Any):
    """Build the ``type`` planner for ``ddn`` and ``horizon`` from config options (module docstring)."""
    if type not in PLANNERS:
        raise PlanningInputError(f"{prefix}.type: {type!r} is not one of {sorted(PLANNERS)}")
    known = planner_options(type)
    for key in options:
        if key not in known:
            raise PlanningInputError(
                f"{prefix}.{key}: unknown option for a {type!r} planner; known options are {known}"
            )
    try:
        return PLANNERS[type](ddn, horizon, **options)
    except PlanningInputError as err:
        message = str(err)
        key = next((k for k in options if message.startswith(k)), None)
        if key is None:
            raise
        raise PlanningInputError(f"{prefix}.{message}") from None
