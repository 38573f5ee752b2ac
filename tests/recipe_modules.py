"""Test helpers for the recipes: compose a recipe's hydra config, and import a recipe script as a module."""

from __future__ import annotations

import importlib.util
import sys
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"


def compose_recipe(config_name: str, *overrides: str):
    """``configs/<config_name>.yaml`` composed with ``overrides``, as hydra gives it to the recipe."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name=config_name, overrides=list(overrides))


@contextmanager
def loaded_recipe(script: str):
    """``recipes/<script>.py`` imported as a module (with ``recipes/`` on the path: recipes import their
    neighbours, compare.py and _cli.py), removed from the path afterwards."""
    sys.path.insert(0, str(RECIPES))
    try:
        spec = importlib.util.spec_from_file_location(f"{script}_recipe", RECIPES / f"{script}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.path.remove(str(RECIPES))
