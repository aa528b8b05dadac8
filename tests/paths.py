"""Where the tests find the repo's own files and the shared data beside the checkout."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
WIND_DATA = REPO / "data" / "wind"
# ../shared/data beside the checkout (CI lays a copy there); EWR_SHARED_DATA overrides it
SHARED_DATA = Path(os.environ.get("EWR_SHARED_DATA", REPO.parent / "shared" / "data"))
