"""Typed experiment configs: frozen dataclasses that read like mappings and round-trip through JSON dicts.

Every experiment's ``default_config()`` returns one (``SimStudyConfig``, ``SlopesConfig``...). They are
frozen, so a run cannot change its own config; ``cfg.replace(...)`` makes a changed copy; ``cfg["key"]`` and
``cfg.key`` both read an entry; ``to_dict()`` is what summary.json records and what ``--set`` edits, and
``from_dict()`` rebuilds the config, checking every entry's type and rejecting unknown keys with a
``ValueError`` that names the entry.
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing

from magic_jax.vehicle import VehicleParams


def _is_config(tp) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _to_plain(x):
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return x.to_dict() if hasattr(x, "to_dict") else dataclasses.asdict(x)
    if isinstance(x, dict):
        return {k: _to_plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_to_plain(v) for v in x]
    return x


def _to_tuple(x):
    return tuple(_to_tuple(v) for v in x) if isinstance(x, (list, tuple)) else x


def _options(tp) -> tuple:
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        return typing.get_args(tp)
    return (tp,)


def _convert(name: str, tp, value):
    """``value`` as the annotated type ``tp`` (a Config, TrainConfig, tuple, number, str, bool, dict or a union)."""
    errors = []
    for option in _options(tp):
        if option is type(None):
            if value is None:
                return None
            errors.append("null")
            continue
        origin = typing.get_origin(option) or option
        if _is_config(origin) and isinstance(value, dict):
            if issubclass(origin, Config):
                return origin.from_dict(value, prefix=f"{name}.")
            try:                                 # another dataclass: TrainConfig (from_dict), VehicleParams
                return origin.from_dict(value) if hasattr(origin, "from_dict") else origin(**value)
            except (TypeError, ValueError) as e:
                raise ValueError(f"config entry {name}: {e}") from None
        if _is_config(origin) and isinstance(value, origin):
            return value
        if origin is tuple and isinstance(value, (list, tuple)):
            return _to_tuple(value)
        if origin is bool and isinstance(value, bool):
            return value
        if origin is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if origin is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if origin in (str, dict) and isinstance(value, origin):
            return value
        if origin is typing.Any:
            return value
        errors.append(getattr(origin, "__name__", str(origin)))
    raise ValueError(f"config entry {name} must be {' or '.join(errors)}, got {value!r}")


def _number(name: str, v, low: float | None = None, *, strict: bool = False):
    """ValueError naming ``name`` unless ``v`` is a finite number >= ``low`` (> with ``strict``)."""
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if ok and low is not None:
        ok = v > low if strict else v >= low
    if not ok:
        bound = "" if low is None else f" {'>' if strict else '>='} {low:g}"
        raise ValueError(f"config entry {name} must be a finite number{bound}, got {v!r}")


def _numbers(name: str, v, length: int | None = None, low: float | None = None, *, strict: bool = False):
    """A scalar or a tuple of ``_number``s (of ``length`` when given)."""
    items = v if isinstance(v, (list, tuple)) else (v,)
    if length is not None and (not isinstance(v, (list, tuple)) or len(v) != length):
        raise ValueError(f"config entry {name} must be a list of {length} numbers, got {v!r}")
    for i, x in enumerate(items):
        _number(f"{name}[{i}]" if isinstance(v, (list, tuple)) else name, x, low, strict=strict)


def _range(name: str, v, low: float | None = None, *, strict: bool = False):
    """A [lo, hi] pair of finite numbers with lo <= hi."""
    _numbers(name, v, 2, low, strict=strict)
    if v[0] > v[1]:
        raise ValueError(f"config entry {name} must be [low, high] with low <= high, got {list(v)}")


def check_config(config, prefix: str = "") -> None:
    """Every entry's allowed range, before any work: ``check(prefix)`` of the config and of every config nested
    in it (depth first), and ``duration_s`` > 0 wherever it is an entry. ``ValueError`` names the entry."""
    if not (dataclasses.is_dataclass(config) and not isinstance(config, type)):
        return
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if isinstance(v, Config):
            check_config(v, f"{prefix}{f.name}.")
    if "duration_s" in [f.name for f in dataclasses.fields(config)]:
        _number(prefix + "duration_s", config.duration_s, 0.0, strict=True)
    if hasattr(config, "check"):
        config.check(prefix)


class Config:
    """Mixin for ``@dataclasses.dataclass(frozen=True)`` experiment configs (see the module docstring)."""

    def __getitem__(self, key: str):
        if key not in self.keys():
            raise KeyError(f"{type(self).__name__} has no entry {key!r}; entries: {list(self.keys())}")
        return getattr(self, key)

    def __contains__(self, key) -> bool:
        return key in self.keys()

    def keys(self):
        return [f.name for f in dataclasses.fields(self)]

    def get(self, key: str, default=None):
        return getattr(self, key) if key in self.keys() else default

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """A JSON-ready dict (nested configs as dicts, tuples as lists)."""
        return {f.name: _to_plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict, prefix: str = ""):
        """The config of a dict like ``to_dict()``'s; missing entries take their defaults."""
        if not isinstance(d, dict):
            raise ValueError(f"config {prefix.rstrip('.') or cls.__name__} must be a mapping, got {d!r}")
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown config entries {[prefix + u for u in unknown]} for {cls.__name__}; "
                             f"entries: {sorted(names)}")
        return cls(**{k: _convert(prefix + k, hints[k], v) for k, v in d.items()})

    @classmethod
    def coerce(cls, config):
        """``config`` itself if it is a ``cls``, else ``cls.from_dict(config)``; the default config for None."""
        if config is None:
            return cls()
        return config if isinstance(config, cls) else cls.from_dict(_to_plain(config))


@dataclasses.dataclass(frozen=True)
class Gains(Config):
    """One of the paper's gain tables (`experiments.gains`): K of the law, the position reference's gains where
    the experiment tracks positions, and the adaptation gains."""

    k_d: tuple | float
    gamma0: float
    Q: float
    R: float
    lam: float
    k_p: tuple | float | None = None
    k_psi: float | None = None

    def check(self, prefix: str = "") -> None:
        """Gains are finite; gamma0 and R > 0 (Gamma and R^-1 must exist), the rest >= 0."""
        for name in ("k_d", "Q", "lam", "k_p", "k_psi"):
            if getattr(self, name) is not None:
                _numbers(prefix + name, getattr(self, name), low=0.0)
        for name in ("gamma0", "R"):
            _number(prefix + name, getattr(self, name), 0.0, strict=True)


@dataclasses.dataclass(frozen=True)
class AdaptationChoice(Config):
    """Which adaptation law (`eq:adapt_law` diagonal / `eq:adapt_law_new` full), sign and discretisation."""

    law: str = "full"
    gamma_sign: int = -1
    discretisation: str = "exact"

    def check(self, prefix: str = "") -> None:
        from magic_jax.adaptation import DISCRETISATIONS, LAWS

        if self.law not in LAWS:
            raise ValueError(f"config entry {prefix}law must be one of {LAWS}, got {self.law!r}")
        if self.gamma_sign not in (-1, 1):
            raise ValueError(f"config entry {prefix}gamma_sign must be -1 or 1, got {self.gamma_sign!r}")
        if self.discretisation not in DISCRETISATIONS:
            raise ValueError(f"config entry {prefix}discretisation must be one of {DISCRETISATIONS}, "
                             f"got {self.discretisation!r}")


@dataclasses.dataclass(frozen=True)
class VelocityReferenceConfig(Config):
    """Random piecewise-constant velocity references (`magic_jax.reference.random_velocity_reference`)."""

    v_range: tuple = (0.0, 1.0)
    omega_range: tuple = (-0.5, 0.5)
    segment_range_s: tuple = (2.0, 6.0)
    tau_smooth_s: float = 0.5

    def check(self, prefix: str = "") -> None:
        _range(prefix + "v_range", self.v_range)
        _range(prefix + "omega_range", self.omega_range)
        _range(prefix + "segment_range_s", self.segment_range_s, 0.0, strict=True)
        _number(prefix + "tau_smooth_s", self.tau_smooth_s, 0.0)


@dataclasses.dataclass(frozen=True)
class BlockMapConfig(Config):
    """The analytic tracked vehicle's world of `sec:simulation`: the 4 x 6-block sand / grass / ice map (B = eta B_n),
    the vehicle constants and the box of random start positions. Shared by `experiments.train`'s world and
    `experiments.tracked_baseline`."""

    dt: float = 0.05
    map_shape: tuple = (120, 240)
    blocks: tuple = (4, 6)
    cell_size_m: float = 0.25
    terrains: tuple = ("sand", "grass", "ice")
    eta: tuple = (0.7, 1.0, 0.4)
    vehicle: VehicleParams = dataclasses.field(default_factory=VehicleParams)   # eq:dynamicsAB constants
    start_box: tuple = (10.0, 50.0, 5.0, 25.0)

    def check(self, prefix: str = "") -> None:
        _number(prefix + "dt", self.dt, 0.0, strict=True)
        for name in ("map_shape", "blocks"):
            v = getattr(self, name)
            if not (isinstance(v, (list, tuple)) and len(v) == 2
                    and all(isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in v)):
                raise ValueError(f"config entry {prefix}{name} must be a list of 2 integers >= 1, got {v!r}")
        _number(prefix + "cell_size_m", self.cell_size_m, 0.0, strict=True)
        if not self.terrains:
            raise ValueError(f"config entry {prefix}terrains must name at least one terrain, got {self.terrains!r}")
        _numbers(prefix + "eta", self.eta, len(self.terrains), 0.0, strict=True)
        _numbers(prefix + "start_box", self.start_box, 4)
