"""Shared test fixtures. Tests that need ../shared skip cleanly without it."""
from __future__ import annotations

import os
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
SHARED = pathlib.Path(os.environ.get("MOCAP7_SHARED", ROOT.parent / "shared"))
FIXTURES = ROOT / "fixtures"


def shared_path(*parts: str) -> pathlib.Path:
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"needs ../shared ({p} absent)")
    return p


@pytest.fixture
def shared():
    return shared_path


@pytest.fixture(scope="session")
def root():
    return ROOT
