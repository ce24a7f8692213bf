"""The three folders install as one namespace, ``autoragdoll.{pipeline,service,worker}``."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import autoragdoll.pipeline
import autoragdoll.service
import autoragdoll.worker

REPO = Path(__file__).resolve().parents[2]
FOLDERS = ("pipeline", "service", "worker")


def _setuptools_config() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_subpackage_is_listed_under_its_installed_name() -> None:
    config = _setuptools_config()
    assert config["package-dir"] == {f"autoragdoll.{f}": f for f in FOLDERS}
    on_disk = {
        "autoragdoll." + ".".join(init.parent.relative_to(REPO).parts)
        for folder in FOLDERS for init in (REPO / folder).rglob("__init__.py")
    }
    assert on_disk == set(config["packages"])


def test_installed_names_resolve_to_this_checkout() -> None:
    for module, folder in zip((autoragdoll.pipeline, autoragdoll.service, autoragdoll.worker),
                              FOLDERS, strict=True):
        assert Path(module.__file__).resolve().parent == (REPO / folder).resolve()


def test_bare_folder_names_are_not_importable_outside_the_checkout(tmp_path: Path) -> None:
    """Nothing of ours is installed as top-level ``pipeline``/``service``/``worker``."""
    for name in FOLDERS:
        done = subprocess.run([sys.executable, "-c", f"import {name}"], cwd=tmp_path,
                              capture_output=True, text=True, timeout=60)
        assert done.returncode != 0 and "ModuleNotFoundError" in done.stderr, name
