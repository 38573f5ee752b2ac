"""The package works from a wheel, without the repository: the vendored annotations and their licence,
the packaged model presets (ddn_rl/conf/model) and the structured configs hydra composes from them."""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: run from a wheel installed into its own folder, the repository on no path
CHECK = textwrap.dedent(
    """
    import sys
    from pathlib import Path

    import ddn_rl
    site = Path(sys.argv[1]).resolve()
    assert Path(ddn_rl.__file__).resolve().is_relative_to(site), ddn_rl.__file__
    from ddn_rl.data.annotations import load_crosstask
    from ddn_rl.data.curation import CurationConfig
    release = load_crosstask()  # the vendored copy, package data
    assets = site / "ddn_rl" / "assets" / "crosstask"
    assert (assets / "LICENSE-CrossTask.txt").is_file() and (assets / "SOURCE.md").is_file()
    from ddn_rl.pipeline import model_config
    ddn = model_config("ddn")
    from ddn_rl.systems import build_system
    small = {**ddn, "latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8}
    system = build_system("ddn", CurationConfig().obs_dim, 105, 3, config=small)
    from hydra import compose, initialize_config_module
    with initialize_config_module("ddn_rl.conf", version_base="1.3"):
        cfg = compose(overrides=["+model=ddn_paper", "+data=base", "data.max_videos=5"])
    print(len(release.tasks), ddn["planner"]["score"], system.system_name, cfg.model.planner.score, cfg.data.max_videos)
    """
)


@pytest.mark.slow  # builds and installs a wheel (about 20 s here)
def test_a_wheel_installed_elsewhere_loads_the_annotations_and_the_model_configs(tmp_path):
    src = tmp_path / "src"  # a copy: the build writes build/ and *.egg-info next to the sources
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "ddn_rl", src / "ddn_rl", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    build = subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path / "dist"), str(src)],
                           capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = glob.glob(str(tmp_path / "dist" / "ddn_rl-*.whl"))
    site = tmp_path / "site"
    install = subprocess.run([*pip, "install", "--no-deps", "-q", "--target", str(site), wheel],
                             capture_output=True, text=True, timeout=600)
    assert install.returncode == 0, install.stderr[-3000:]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(site)
    run = subprocess.run([sys.executable, "-c", CHECK, str(site)], capture_output=True, text=True, timeout=600,
                         cwd=tmp_path, env=env)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.split() == ["18", "likelihood", "ddn", "distance", "5"]
