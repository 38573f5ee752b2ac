"""The recipes' ``--help``: only the config groups the recipe composes, with their options.

Hydra's default help lists every group under ``configs/`` (``compare`` in the training recipe,
``model`` and ``optim`` in the evaluation recipe), most of which a recipe cannot take. The recipes'
help template (``configs/hydra/help/recipe.yaml``) instead calls the ``recipe_groups`` resolver, which
lists the groups of the recipe's own defaults list (``hydra.runtime.choices``) with every option hydra
can find for each, the chosen one marked. :func:`install` registers it; each recipe calls it on import,
before hydra composes anything.

Examples:
    >>> install()
    >>> print(format_groups({"model": "ddn", "hydra/help": "recipe", "data": "default"},
    ...                     {"model": ["ddn", "retrieval"], "data": ["default", "real"]}))
    data: default*, real
    model: ddn*, retrieval
"""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

RESOLVER = "recipe_groups"


def format_groups(choices: Mapping[str, str | None], options: Mapping[str, Sequence[str]] | Callable[[str], Sequence[str]]) -> str:
    """``group: option, option*, ...`` for every non-hydra group of ``choices`` (``*`` = the chosen one)."""
    lines = []
    for group in sorted(g for g in choices if not (g == "hydra" or g.startswith("hydra/"))):
        found = options(group) if callable(options) else options.get(group, [])
        chosen = choices[group]
        names = [f"{o}*" if o == chosen else str(o) for o in sorted(found)]
        lines.append(f"{group}: {', '.join(names) or chosen}")
    return "\n".join(lines)


def _groups_of_this_recipe(*, _root_) -> str:
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    choices = OmegaConf.to_container(_root_.hydra.runtime.choices, resolve=False)
    loader = GlobalHydra.instance().config_loader() if GlobalHydra.instance().is_initialized() else None
    return format_groups(choices, (lambda g: loader.get_group_options(g)) if loader is not None else {})


def install() -> None:
    """Register the ``recipe_groups`` resolver (once; later calls do nothing)."""
    from omegaconf import OmegaConf

    if not OmegaConf.has_resolver(RESOLVER):
        OmegaConf.register_new_resolver(RESOLVER, _groups_of_this_recipe)
