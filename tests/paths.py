"""Where the tests find the repo's own files and the shared data beside the checkout."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# ../shared/data beside the checkout (CI lays a copy there); EWR_SHARED_DATA overrides it
SHARED_DATA = Path(os.environ.get("EWR_SHARED_DATA", REPO.parent / "shared" / "data"))
# the public wind logs the project replays (never shipped in the repo): read in place
WIND_DATA = SHARED_DATA / "wind"
CLIMATE_DATA = SHARED_DATA / "climate"

needs_shared_wind = pytest.mark.skipif(
    not (WIND_DATA / "iem_asos_CLE_2010-10-23_28_storm.csv").is_file(),
    reason=f"the public wind logs are not shipped with the repo; expected in {WIND_DATA} "
           "(../shared/data/wind beside the checkout, or set EWR_SHARED_DATA)")
needs_shared_climate = pytest.mark.skipif(
    not CLIMATE_DATA.is_dir(),
    reason=f"the hourly ASOS years are not shipped with the repo; expected in {CLIMATE_DATA} "
           "(../shared/data/climate beside the checkout, or set EWR_SHARED_DATA)")


def wind_log(name: str) -> Path:
    """A public wind log of ``WIND_DATA``; skips the calling test (with where it looked) when it is absent."""
    p = WIND_DATA / name
    if not p.is_file():
        pytest.skip(f"public wind log {name} not found in {WIND_DATA} (not shipped with the repo; "
                    "../shared/data/wind beside the checkout, or set EWR_SHARED_DATA)")
    return p
