"""Procedure-planning systems (DDN, its ablations, the baselines) behind one interface.

Examples:
    >>> from ddn_rl.systems import available_systems, build_system
    >>> {"ddn", "ddn_no_t", "ddn_no_p", "ddn_paper"} <= set(available_systems())
    True
    >>> system = build_system("ddn_no_t", 16, 5, 3, config={"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8})
    >>> system.system_name, system.trainable
    ('ddn_no_t', True)
"""

from ddn_rl.systems.base import PlanningSystem, SYSTEMS, available_systems, build_system, register_system

__all__ = ["PlanningSystem", "SYSTEMS", "available_systems", "build_system", "register_system"]
