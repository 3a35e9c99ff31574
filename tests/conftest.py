"""Shared fixtures. Real data lives in ../shared/data beside the checkout; tests that need it skip,
saying why, when it is absent (a user's fresh clone has no ../shared)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = Path(os.environ.get("KINEFUSE_SHARED_DATA", ROOT.parent / "shared" / "data"))


def shared_data(*parts: str) -> Path:
    """Path inside ../shared/data, or skip the calling test with the reason."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"needs the real recordings at {p} (../shared/data is not beside this clone)")
    return p


@pytest.fixture
def shared() -> type:
    """``shared.path('broad', 'x.hdf5')`` -> Path or skip."""

    class _Shared:
        path = staticmethod(shared_data)

    return _Shared
