"""Typed configuration loaded from TOML.

Each section of a TOML file maps to one frozen dataclass; a missing section or key means the
default (the paper's values, Table "Key UAV parameters"). An unknown key, a wrong type or an
out-of-range value raises :class:`ConfigError` naming the file, the section and the key.

Use :func:`load_section` for any dataclass (the simulator's configs reuse it) and
:func:`load_uav_config` for ``configs/uav.toml``.
"""

from __future__ import annotations

import dataclasses
import difflib
import sys
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from agent.core.errors import ConfigError
from agent.core._validate import check, check_finite_range  # noqa: F401  (re-exported)

T = TypeVar("T")

REPO_ROOT = Path(__file__).resolve().parents[2]


def _config_dir() -> Path:
    """The shipped configs: ``configs/`` of a source checkout, else the copy ``pip install .`` puts under
    ``<prefix>/share/ewr/configs`` (pyproject's data-files), so a lean install on a companion has its defaults."""
    here = REPO_ROOT / "configs"
    return here if here.is_dir() else Path(sys.prefix) / "share" / "ewr" / "configs"


CONFIG_DIR = _config_dir()
DEFAULT_UAV_CONFIG = CONFIG_DIR / "uav.toml"


def read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def _coerce(value: Any, typ: Any, where: str) -> Any:
    origin = typing.get_origin(typ)
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(typ)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if dataclasses.is_dataclass(typ):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return _build(typ, value, where)
    return value


def _build(cls: type[T], table: Mapping[str, Any], where: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        if key not in fields:
            close = difflib.get_close_matches(key, list(fields), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(f"{where}: unknown key '{key}'{hint}")
        kwargs[key] = _coerce(value, hints[key], f"{where}.{key}")
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{where}.{exc}") from None


def load_section(cls: type[T], table: Mapping[str, Any] | None, where: str) -> T:
    """Build dataclass ``cls`` from a TOML table; ``where`` prefixes every error (file [section])."""
    return _build(cls, table or {}, where)


def load_sections(path: str | Path, sections: Mapping[str, type]) -> dict[str, Any]:
    """Load several sections of one file; unknown top-level sections are errors too."""
    path = Path(path)
    data = read_toml(path)
    for name in data:
        if name not in sections:
            close = difflib.get_close_matches(name, list(sections), n=1)
            hint = f" (did you mean '[{close[0]}]'?)" if close else ""
            raise ConfigError(f"{path}: unknown section '[{name}]'{hint}")
    out = {}
    for name, cls in sections.items():
        table = data.get(name, {})
        if not isinstance(table, Mapping):
            raise ConfigError(f"{path}: '{name}' must be a table [{name}]")
        out[name] = load_section(cls, table, f"{path}: [{name}]")
    return out


def load_model_params(path: str | Path | None = None):
    """Load ``configs/uav.toml`` (or ``path``) into :class:`agent.core.params.ModelParams`."""
    from agent.core.params import MarginParams, ModelParams, PlannerParams, PowerModelParams, UavParams

    secs = load_sections(path or DEFAULT_UAV_CONFIG, {
        "uav": UavParams, "power_model": PowerModelParams, "planner": PlannerParams, "margin": MarginParams,
        **_power_calibration_section(),      # validated here, read by load_power_calibration
    })
    power = secs["power_model"]
    src = Path(path or DEFAULT_UAV_CONFIG)
    if "model_error_rel" in (read_toml(src).get("power_model") or {}):
        raise ConfigError(f"{src}: [power_model] model_error_rel: not a key; the power-model term is set from "
                          f"[power_calibration] fit_rel_error (`ewr calibrate --power`)")
    cal = secs.get("power_calibration")
    if cal is not None and cal.legs > 0:     # the budget's power-model term: z fit_rel_error, one-sided
        from statistics import NormalDist

        z = NormalDist().inv_cdf(secs["planner"].confidence)
        power = dataclasses.replace(power, model_error_rel=z * cal.fit_rel_error)
    return ModelParams(uav=secs["uav"], power=power, planner=secs["planner"], margin=secs["margin"])


def _power_calibration_section() -> dict:
    from agent.core.estimation.power_fit import PowerCalibration

    return {"power_calibration": PowerCalibration}


def load_power_calibration(path: str | Path | None = None):
    """``[power_calibration]`` of ``configs/uav.toml`` (or ``path``), written by ``ewr calibrate --power``, as
    :class:`agent.core.estimation.power_fit.PowerCalibration`; None when the file has no such section."""
    from agent.core.estimation.power_fit import PowerCalibration

    p = Path(path or DEFAULT_UAV_CONFIG)
    table = read_toml(p).get("power_calibration")
    if table is None:
        return None
    return load_section(PowerCalibration, table, f"{p}: [power_calibration]")


DEFAULT_ESTIMATOR_CONFIG = CONFIG_DIR / "estimator.toml"
_FLEET_WIND_CACHE: dict = {}


def load_fleet_wind_params(path: str | Path | None = None):
    """``configs/estimator.toml`` [fleet_wind] (or ``path``'s) as :class:`agent.core.estimation.params.FleetWindParams`:
    the one source of the fleet wind map's parameters for every consumer (the coordinator, the fleet client,
    the agent's decision_inputs and ``ewr replay``, the benches). Loaded once per path (the file is a
    deployment constant); the default file missing means the built-in defaults."""
    from agent.core.estimation.params import SECTIONS

    p = Path(path) if path is not None else DEFAULT_ESTIMATOR_CONFIG
    key = str(p.resolve())
    if key not in _FLEET_WIND_CACHE:
        if path is None and not p.exists():
            from agent.core.estimation.params import FleetWindParams

            _FLEET_WIND_CACHE[key] = FleetWindParams()
        else:
            raw = read_toml(p).get("fleet_wind", {})
            for k in ("arrival_age_q_m2_s3", "arrival_speed_m_s"):
                if k in raw:
                    raise ConfigError(f"{p}: [fleet_wind] {k}: set in configs/agent.toml [wind_map] "
                                      f"({k.replace('arrival_age', 'age')}), its one definition; remove it here")
            _FLEET_WIND_CACHE[key] = load_sections(p, SECTIONS)["fleet_wind"]
    return _FLEET_WIND_CACHE[key]
