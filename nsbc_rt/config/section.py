"""Typed, checked access to one TOML table of a config file.

:class:`Section` rejects unknown keys and impossible values with a
:class:`~nsbc_rt.errors.ConfigError` that names the key and the file; every
part of :mod:`nsbc_rt.config` reads its tables through it.  Not real-time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

from nsbc_rt.errors import ConfigError

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (about 3 ms at start-up)
if TYPE_CHECKING:
    from typing import Any


class Section:
    """Typed, checked access to one TOML table; unknown keys are errors."""

    def __init__(self, data: Any, key: str, file: str):
        if not isinstance(data, Mapping):
            raise ConfigError("must be a table", file=file, key=key)
        self.data = data
        self.key = key
        self.file = file
        self.used: set[str] = set()

    def _name(self, name: str) -> str:
        return f"{self.key}.{name}" if self.key else name

    def error(self, name: str, message: str) -> ConfigError:
        return ConfigError(message, file=self.file, key=self._name(name))

    def raw(self, name: str, default: Any = ...) -> Any:
        self.used.add(name)
        if name in self.data:
            return self.data[name]
        if default is ...:
            raise self.error(name, "is required")
        return default

    def number(
        self,
        name: str,
        default: Any = ...,
        *,
        check: Callable[[float], bool] | None = None,
        what: str = "",
    ) -> float:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(name, f"must be a number, not {value!r}")
        value = float(value)
        if not math.isfinite(value) and value != math.inf:
            raise self.error(name, f"must be finite, not {value!r}")
        if check is not None and not check(value):
            raise self.error(name, f"must be {what}, not {value!r}")
        return value

    def positive(self, name: str, default: Any = ..., *, maximum: float = math.inf,
                 unit: str = "") -> float:
        """A number > 0 and, with ``maximum``, <= ``maximum`` [``unit``] (a plausible bound)."""
        return self.number(name, default, check=lambda v: 0 < v < math.inf and v <= maximum,
                           what="> 0" + _at_most(maximum, unit))

    def non_negative(self, name: str, default: Any = ..., *, maximum: float = math.inf,
                     unit: str = "") -> float:
        """A number >= 0 and, with ``maximum``, <= ``maximum`` [``unit``]."""
        return self.number(name, default, check=lambda v: 0 <= v < math.inf and v <= maximum,
                           what=">= 0" + _at_most(maximum, unit))

    def integer(self, name: str, default: Any = ..., *, minimum: int | None = None,
                maximum: int | None = None) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"must be an integer, not {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(name, f"must be >= {minimum}, not {value!r}")
        if maximum is not None and value > maximum:
            raise self.error(name, f"must be <= {maximum}, not {value!r}")
        return value

    def boolean(self, name: str, default: Any = ...) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, f"must be true or false, not {value!r}")
        return value

    def string(self, name: str, default: Any = ..., *, choices: tuple[str, ...] = (),
               max_length: int = 4096) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise self.error(name, f"must be a string, not {value!r}")
        if len(value) > max_length:
            raise self.error(name, f"must be at most {max_length} characters, not "
                                   f"{len(value)}")
        if choices and value not in choices:
            raise self.error(name, f"must be one of {', '.join(choices)}, not {value!r}")
        return value

    def numbers(self, name: str, default: Any = ..., *, length: int | None = None,
                max_length: int = 64, finite: bool = False) -> tuple:
        """A list of numbers (``finite``: no ``inf`` either; at most ``max_length``)."""
        value = self.raw(name, default)
        if not isinstance(value, list | tuple) or any(
            isinstance(v, bool) or not isinstance(v, int | float) for v in value
        ):
            raise self.error(name, f"must be a list of numbers, not {_brief(value)}")
        if length is not None and len(value) != length:
            raise self.error(name, f"must hold {length} numbers, not {len(value)}")
        if len(value) > max_length:
            raise self.error(name, f"must hold at most {max_length} numbers, not {len(value)}")
        if not all(math.isfinite(v) or (v == math.inf and not finite) for v in value):
            raise self.error(name, "must hold finite numbers")
        return tuple(float(v) for v in value)

    def sub(self, name: str, default: Any = ...) -> Section:
        value = self.raw(name, default)
        return Section(value, self._name(name), self.file)

    def subs(self, name: str) -> list[Section]:
        value = self.raw(name, [])
        if not isinstance(value, list):
            raise self.error(name, "must be an array of tables ([[...]])")
        return [Section(v, f"{self._name(name)}[{i}]", self.file) for i, v in enumerate(value)]

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.error(unknown[0], "is not a known key" + (
                f" (unknown keys: {', '.join(unknown)})" if len(unknown) > 1 else ""))


def _at_most(maximum: float, unit: str) -> str:
    """`` and <= 2 m``-style text of an upper bound (empty without one)."""
    if maximum == math.inf:
        return ""
    return f" and <= {maximum:g}" + (f" {unit}" if unit else "")


def _brief(value: Any, limit: int = 80) -> str:
    """``repr`` of a config value, cut to ``limit`` characters (one line in any message)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def band(section: Section, name: str, default: tuple[float, float],
          nyquist_hz: float) -> tuple[float, float]:
    low, high = section.numbers(name, list(default), length=2)
    if not 0 < low < high:
        raise section.error(name, f"must be 0 < low < high, not [{low}, {high}]")
    if high >= nyquist_hz:
        raise section.error(
            name, f"upper corner {high} Hz must be below the Nyquist frequency {nyquist_hz} Hz")
    return (low, high)
