"""Shared test fixtures: procedural sample figures and the ../shared/models path.

``shared_models`` gives the directory of real test meshes (``/work/shared/models`` beside
the repository) and skips the test when a fresh clone has no ``../shared``. Use
``SHARED_MODELS`` / ``shared_model_files()`` for parametrising at collection time, and
call ``require_shared_models()`` inside such a test to skip cleanly.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from autoragdoll.pipeline import samples

SHARED_MODELS: Path = Path(__file__).resolve().parents[1].parent / "shared" / "models"
SHARED_SKIP_REASON = "../shared/models not present (fresh clone)"
# Files in ../shared/models that are not meshes (skeleton and rig sidecars, the manifest).
SIDECAR_SUFFIXES: tuple[str, ...] = (".tgf", "_rig.txt", ".md")


def shared_model_files() -> list[Path]:
    """Every mesh file in ../shared/models (sidecars excluded), sorted; [] when absent."""
    if not SHARED_MODELS.is_dir():
        return []
    return sorted(
        p for p in SHARED_MODELS.iterdir()
        if p.is_file() and not p.name.endswith(SIDECAR_SUFFIXES)
    )


def require_shared_models() -> Path:
    """Return the ../shared/models directory, skipping the calling test when absent."""
    if not SHARED_MODELS.is_dir():
        pytest.skip(SHARED_SKIP_REASON)
    return SHARED_MODELS


@pytest.fixture(scope="session")
def shared_models() -> Path:
    """The ../shared/models directory; skips when it is absent (fresh clone)."""
    return require_shared_models()


@pytest.fixture(scope="session")
def humanoid_sample() -> samples.Sample:
    """Procedural T-pose humanoid with ground-truth joints."""
    return samples.make("humanoid")


@pytest.fixture(scope="session")
def quadruped_sample() -> samples.Sample:
    """Procedural four-legged animal with ground-truth joints."""
    return samples.make("quadruped")


@pytest.fixture(scope="session")
def octopus_sample() -> samples.Sample:
    """Procedural eight-armed figure with ground-truth joints."""
    return samples.make("octopus")
