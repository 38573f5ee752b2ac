"""The commands and paths README.md and docs/*.md give are the project's: every ``python recipes/<name>.py
key=value ...`` composes with hydra as written (an unknown key, a group option that does not exist or a
closed struct node would make the recipe exit with status 1), and every repository path they name exists."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from recipe_modules import ROOT

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: ``python recipes/<name>.py`` and its arguments, up to the end of the line or of the code span
COMMAND = re.compile(r"python (?:-m )?recipes/(\w+)\.py((?: +(?:'[^']*'|\"[^\"]*\"|[^ \n`|;&#'\"]+))*)")
#: placeholders the docs use for a value the reader supplies
PLACEHOLDER = re.compile(r"\.\.\.|…|<[^>]*>")
#: a repository path in a code span (``configs/...``, ``ddn_rl/...``, ...)
REPO_PATH = re.compile(r"`((?:configs|ddn_rl|tests|benchmarks|recipes|docs)/[^` ]*)`")


def _commands(doc: Path):
    text = doc.read_text()
    for m in COMMAND.finditer(text):
        line = text.count("\n", 0, m.start()) + 1
        words = [w for w in shlex.split(m.group(2)) if "=" in w and not w.startswith("-")]
        yield line, m.group(1), [w for w in words if not PLACEHOLDER.search(w)]


def _expand(path: str) -> list[str]:
    """``a/{b,c}/d`` -> ``a/b/d``, ``a/c/d``."""
    m = re.search(r"\{([^{}]*)\}", path)
    if not m:
        return [path]
    return [p for alt in m.group(1).split(",") for p in _expand(path[:m.start()] + alt + path[m.end():])]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_documented_recipe_command_composes(doc):
    from hydra import compose, initialize_config_dir

    import ddn_rl.conf

    ddn_rl.conf.register_configs()
    refused = []
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        for line, recipe, overrides in _commands(doc):
            assert (ROOT / "recipes" / f"{recipe}.py").exists(), f"{doc.name}:{line}: no recipes/{recipe}.py"
            try:
                compose(config_name=recipe, overrides=overrides)
            except Exception as err:  # hydra's refusal: what the recipe would exit with status 1 for
                refused.append(f"{doc.name}:{line}: {' '.join(overrides)}: {str(err.__cause__ or err).splitlines()[0]}")
    assert not refused, "\n".join(refused)


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_documented_repository_path_exists(doc):
    missing = []
    for i, text in enumerate(doc.read_text().splitlines(), 1):
        for m in REPO_PATH.finditer(text):
            path = re.split(r"::|:\d", m.group(1))[0].rstrip(".,;)")
            if PLACEHOLDER.search(path):
                continue
            for p in _expand(path):
                if (ROOT / p).exists() or ("*" in p and any(ROOT.glob(p))):
                    continue
                module = p.rsplit(".", 1)[0] + ".py"  # module.function, e.g. ddn_rl/utils/jobs.run_jobs
                if "." in p.rsplit("/", 1)[-1] and (ROOT / module).exists():
                    continue
                missing.append(f"{doc.name}:{i}: {p}")
    assert not missing, "\n".join(missing)
