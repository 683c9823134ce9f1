"""Plain parameter dataclasses built from config mappings, with errors that name the key.

Hydra stays at the edges: a CLI hands ``cfg.data.mill`` (a plain dict) to
:meth:`Params.from_dict`, which rejects unknown names and impossible values before any
work starts, naming the full config key (``data.mill.sensor_noise_sd ...``). A field whose
default is itself a :class:`Params` (``eval.verdict``) is a nested block, read and checked
under its own key (``eval.verdict.plan_dither_frac ...``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Self

from flatness.schema import ConfigError


@dataclass
class Params:
    """Base of the parameter dataclasses: generic checks plus :meth:`check_values`.

    Generic rules: lists have the length of their default (unless named in
    ``VARIABLE_LENGTH``, then they must be non-empty), every number is finite, a field
    whose name ends in ``_sd`` or ``_frac`` (a noise level or a share) is ``>= 0``, and a
    nested block (a field whose default is a :class:`Params`) passes its own checks.
    """

    VARIABLE_LENGTH: ClassVar[tuple[str, ...]] = ()

    def check(self, key: str) -> None:
        """Raise :class:`ConfigError` naming ``key.<field>`` for an impossible value."""
        template = type(self)()
        for f in fields(self):
            value = getattr(self, f.name)
            default = getattr(template, f.name)
            if isinstance(default, Params):
                if not isinstance(value, type(default)):
                    raise self.error(key, f.name, "must be a mapping of its parameters")
                value.check(f"{key}.{f.name}")
                continue
            if isinstance(default, list):
                if f.name in self.VARIABLE_LENGTH:
                    if not isinstance(value, list) or not value:
                        raise self.error(key, f.name, "must be a non-empty list")
                elif not isinstance(value, list) or len(value) != len(default):
                    raise self.error(key, f.name, f"must be a list of {len(default)} entries")
            if isinstance(default, bool):
                if not isinstance(value, bool):
                    raise self.error(key, f.name, "must be true or false")
                continue
            if not isinstance(default, int | float | list) or (
                isinstance(default, list) and default and isinstance(default[0], str)
            ):
                continue  # mappings, strings, lists of names: check_values decides
            for v in value if isinstance(value, list) else [value]:
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise self.error(key, f.name, "must hold numbers")
                if not math.isfinite(v):
                    raise self.error(key, f.name, "must be finite")
                if (f.name.endswith("_sd") or f.name.endswith("_frac")) and v < 0:
                    raise self.error(key, f.name, "is a noise level or share and must be >= 0")
        self.check_values(key)

    def check_values(self, key: str) -> None:
        """Rules specific to a parameter set; override."""

    def error(self, key: str, name: str, why: str) -> ConfigError:
        return ConfigError(f"{key}.{name} {why}, got {getattr(self, name)!r}")

    def require_positive(self, key: str, *names: str) -> None:
        for name in names:
            value = getattr(self, name)
            if any(v <= 0 for v in (value if isinstance(value, list) else [value])):
                raise self.error(key, name, "must be > 0")

    @classmethod
    def from_dict(cls, values: dict[str, Any] | None, key: str) -> Self:
        """Build from a config mapping; unknown names and bad values raise ConfigError."""
        values = dict(values or {})
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ConfigError(f"{key}: unknown parameter(s) {unknown}; known: {known}")
        template = cls()
        for name, value in values.items():
            default = getattr(template, name)
            if isinstance(default, Params) and (value is None or isinstance(value, Mapping)):
                values[name] = type(default).from_dict(value, f"{key}.{name}")
            elif isinstance(value, list | tuple):
                values[name] = list(value)
        obj = cls(**values)
        obj.check(key)
        return obj
