"""Shared fixtures.

* ``shared``: the ``../shared`` folder beside the repository (real public fixtures). Tests that
  use it skip when it is absent, and fail instead when ``MOB_REQUIRE_SHARED=1`` (as in CI).
* ``mannequin``: the embedded body model, loaded once per session.
* ``walk_path``: the real AMASS walk (SMPL-H, 120 fps) from ``../shared``.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def require_shared() -> Path:
    if not SHARED.is_dir():
        if os.environ.get("MOB_REQUIRE_SHARED") == "1":
            pytest.fail(f"MOB_REQUIRE_SHARED=1 but {SHARED} is missing")
        pytest.skip(f"{SHARED} not present")
    return SHARED


@pytest.fixture(scope="session")
def shared() -> Path:
    return require_shared()


@pytest.fixture(scope="session")
def walk_path(shared) -> Path:
    path = shared / "data/motion/amass/walk_female_120fps.npz"
    if not path.is_file():
        pytest.fail(f"{path} is missing from ../shared")
    return path


@pytest.fixture(scope="session")
def mannequin():
    from mob_builder.body import load_body_model

    return load_body_model("mannequin")
