"""The systems the paper compares DDN against, each a registered :class:`~ddn_rl.systems.PlanningSystem`.

Importing this package registers them (``model=<name>``): ``random``, ``retrieval``, ``wltdo``,
``uaaa``, ``upn``, ``diffusion`` (PDPP; procedure planning; ``random`` and ``retrieval`` also order walkthrough clips) and
``visual_ordering``, ``causal_infogan`` (walkthrough planning only: ``supports_planning = False``).
``docs/baselines.md`` says what each one is and how it is trained and planned.

Examples:
    >>> from ddn_rl.systems import available_systems
    >>> {"random", "retrieval", "wltdo", "uaaa", "upn", "diffusion", "visual_ordering", "causal_infogan"} <= set(available_systems())
    True
"""

from ddn_rl.baselines.causal_infogan import CausalInfoGANSystem
from ddn_rl.baselines.diffusion import DiffusionSystem
from ddn_rl.baselines.random import RandomSystem
from ddn_rl.baselines.retrieval import RetrievalSystem
from ddn_rl.baselines.uaaa import UAAASystem
from ddn_rl.baselines.upn import UPNSystem
from ddn_rl.baselines.visual_ordering import VisualOrderingSystem
from ddn_rl.baselines.wltdo import WLTDOSystem

#: systems of this package that plan action sequences / order walkthrough clips
PROCEDURE_BASELINES = ("random", "retrieval", "wltdo", "uaaa", "upn", "diffusion")
WALKTHROUGH_BASELINES = ("random", "retrieval", "visual_ordering", "causal_infogan")

__all__ = [
    "CausalInfoGANSystem",
    "DiffusionSystem",
    "PROCEDURE_BASELINES",
    "RandomSystem",
    "RetrievalSystem",
    "UAAASystem",
    "UPNSystem",
    "VisualOrderingSystem",
    "WALKTHROUGH_BASELINES",
    "WLTDOSystem",
]
