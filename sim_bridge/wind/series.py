"""The validated wind series every log reader yields (the contract between readers and the wind field).

Conventions (``../shared/data/wind/README.md``): ``dir_from_deg`` is the direction the wind blows
FROM, degrees true in [0, 360); speeds in m/s (1 kt = 0.514444 m/s); values are 10 m anemometer
means. A calm is speed 0 (direction 0). A METAR ``VRB`` direction is variable: ``variable`` is True,
the speed is kept and the mean vector is taken as zero (the speed still drives turbulence).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from agent.core.wind import KNOT_M_S  # noqa: E402,F401  (one definition, in the core)


@dataclasses.dataclass(frozen=True)
class WindSeries:
    station: str
    source: str                 # file path or description
    t_s: np.ndarray             # UTC POSIX seconds, float64, strictly increasing
    speed_m_s: np.ndarray       # float64, >= 0
    dir_from_deg: np.ndarray    # float64 in [0, 360); NaN where variable (VRB)
    gust_m_s: np.ndarray        # float64, NaN where the log has no gust
    variable: np.ndarray        # bool, METAR VRB
    height_m: float = 10.0      # anemometer height

    def __post_init__(self) -> None:
        n = len(self.t_s)
        for name in ("speed_m_s", "dir_from_deg", "gust_m_s", "variable"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"WindSeries {self.source}: {name} has {len(getattr(self, name))} rows, t_s has {n}")
        if n and np.any(np.diff(self.t_s) <= 0):
            raise ValueError(f"WindSeries {self.source}: t_s must be strictly increasing")

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def wind_ne_m_s(self) -> np.ndarray:
        """(n, 2) mean vector (north, east) the wind blows TOWARD; zero for calm and variable rows."""
        th = np.deg2rad(np.nan_to_num(self.dir_from_deg))
        s = np.where(self.variable, 0.0, self.speed_m_s)
        return np.stack([-s * np.cos(th), -s * np.sin(th)], axis=-1)
