"""Where the project finds the public wind data it replays but does not ship.

The real logs (the storm logs of ``wind/``, the years of hourly ASOS of ``climate/``) were fetched from
public repositories; they live in a shared data folder beside the checkout and are read in place, never
copied into the repository. Search rule, for a configured path that starts with ``../shared/data/``:

1. ``$EWR_SHARED_DATA/<rest>`` when the ``EWR_SHARED_DATA`` environment variable names a folder;
2. the path as given, relative to the working directory;
3. the path relative to the repository root (``<repo>/../shared/data/<rest>``: the folder beside the
   checkout, where CI lays a copy).

Any other path is resolved as given (absolute or relative to the working directory), then relative to the
repository root. :func:`shared_data_dir` is the folder of rule 1, else rule 3.
"""

from __future__ import annotations

import os
from pathlib import Path

from agent.adapters.toml_config import REPO_ROOT

SHARED_PREFIX = "../shared/data/"
ENV = "EWR_SHARED_DATA"
STORM_LOG = "iem_asos_CLE_2010-10-23_28_storm.csv"     # the Cleveland log of the 2010-10-26 Midwest storm


def shared_data_dir() -> Path:
    """The shared data folder: ``$EWR_SHARED_DATA`` if set, else ``../shared/data`` beside the checkout."""
    env = os.environ.get(ENV)
    return Path(env).expanduser() if env else REPO_ROOT.parent / "shared" / "data"


def shared_path(*parts: str) -> Path:
    """A path inside the shared data folder (not checked: see :func:`require_shared`)."""
    return shared_data_dir().joinpath(*parts)


def storm_log() -> Path:
    """The default storm log of the command-line tools (``wind/iem_asos_CLE_...``), in the shared folder."""
    return shared_path("wind", STORM_LOG)


def candidates(p: str) -> list[Path]:
    """Where a configured path is looked for, in order (the module docstring's search rule)."""
    out: list[Path] = []
    norm = p.replace("\\", "/")
    if norm.startswith(SHARED_PREFIX) and os.environ.get(ENV):
        out.append(shared_data_dir() / norm[len(SHARED_PREFIX):])
    out.append(Path(p).expanduser())
    out.append(REPO_ROOT / p)
    return out


def missing_hint(p: str) -> str:
    """An explanation to append when a shared-data path was not found."""
    if p.replace("\\", "/").startswith(SHARED_PREFIX):
        return (f"; the public wind data are not shipped with the repository: they are read from "
                f"{shared_data_dir()} (the shared data folder beside the checkout, or set {ENV})")
    return ""


def require_shared(path: Path, what: str = "wind log") -> Path:
    """``path`` if it exists, else a FileNotFoundError that says where the shared data are expected."""
    if not Path(path).exists():
        raise FileNotFoundError(f"{what} {path} not found: the public wind data are not shipped with the "
                                f"repository; they are read from {shared_data_dir()} (the shared data folder "
                                f"beside the checkout, or set {ENV})")
    return Path(path)
