"""Strict reading of TOML tables: every key is known, typed and in range, or the load fails.

Each accessor names the full dotted key in its error, so a bad file is fixed in one look.
A :class:`Table` remembers which keys were read; :meth:`Table.finish` rejects the rest.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeGuard, TypeVar

from implementd.core.ranges import Range, is_real
from implementd.errors import ConfigError

_T = TypeVar("_T")


def load_toml(path: str | Path, *, error: type[ConfigError] = ConfigError) -> Table:
    """Parse a TOML file into a :class:`Table`; a missing or broken file names itself."""
    file = Path(path)
    try:
        with file.open("rb") as handle:
            data = tomllib.load(handle)
    except FileNotFoundError as err:
        raise error(str(file), "file not found") from err
    except OSError as err:
        raise error(str(file), f"cannot be read: {err.strerror or err}") from err
    except tomllib.TOMLDecodeError as err:
        raise error(str(file), f"is not valid TOML: {err}") from err
    except UnicodeDecodeError as err:  # tomllib decodes the bytes before parsing
        raise error(str(file), f"is not valid TOML: not UTF-8 ({err.reason})") from err
    return Table(data, "", error=error, origin=file)


class Table:
    """A TOML table being read; ``prefix`` is its dotted position in the file."""

    def __init__(
        self,
        data: Mapping[str, Any],
        prefix: str,
        *,
        error: type[ConfigError] = ConfigError,
        origin: Path | None = None,
    ) -> None:
        self._data = data
        self._prefix = prefix
        self._seen: set[str] = set()
        self._error = error
        self.origin = origin

    def key(self, name: str) -> str:
        return f"{self._prefix}.{name}" if self._prefix else name

    def fail(self, name: str, reason: str) -> ConfigError:
        return self._error(self.key(name), reason)

    def __contains__(self, name: str) -> bool:
        return name in self._data

    def names(self) -> list[str]:
        """The keys present in this table, in file order (for tables of named sub-tables)."""
        return list(self._data)

    def is_array(self, name: str) -> bool:
        """True when ``name`` is present and holds an array (a key that takes one or many)."""
        return isinstance(self._data.get(name), list)

    def _raw(self, name: str) -> Any:
        self._seen.add(name)
        return self._data[name]

    def table(self, name: str, *, required: bool = False) -> Table:
        if name not in self._data:
            if required:
                raise self.fail(name, "missing table")
            self._seen.add(name)
            return Table({}, self.key(name), error=self._error, origin=self.origin)
        value = self._raw(name)
        if not isinstance(value, dict):
            raise self.fail(name, f"must be a table, got {type(value).__name__}")
        return Table(value, self.key(name), error=self._error, origin=self.origin)

    def tables(self, name: str) -> list[Table]:
        if name not in self._data:
            self._seen.add(name)
            return []
        value = self._raw(name)
        if not isinstance(value, list) or not all(isinstance(item, dict) for item in value):
            raise self.fail(name, "must be an array of tables ([[...]])")
        return [
            Table(item, f"{self.key(name)}[{index}]", error=self._error, origin=self.origin)
            for index, item in enumerate(value)
        ]

    def _scalar(
        self,
        name: str,
        default: _T | None,
        accept: Callable[[object], TypeGuard[_T]],
        expected: str,
    ) -> tuple[_T, bool]:
        """``(value, from_file)``: the value if it is ``expected`` (``accept``), else the
        default (marked read); missing without a default."""
        if name not in self._data:
            if default is None:
                raise self.fail(name, "missing")
            self._seen.add(name)
            return default, False
        value = self._raw(name)
        if not accept(value):
            raise self.fail(name, f"must be {expected}, got {type(value).__name__}")
        return value, True

    def number(
        self,
        name: str,
        default: float | None = None,
        *,
        low: float = -math.inf,
        high: float = math.inf,
        low_open: bool = False,
        unit: str = "",
        within: Range | None = None,
    ) -> float:
        """A finite number in ``[low, high]`` (``(low, high]`` with ``low_open``), or in
        ``within`` (a domain type's declared :class:`Range`, unit included) when given."""
        if within is not None:
            low, high, low_open, unit = within.low, within.high, within.low_open, within.unit
        value, given = self._scalar(name, default, is_real, f"a number{_unit(unit)}")
        if not given:
            return value
        number = float(value)
        if not math.isfinite(number):
            raise self.fail(name, f"must be finite, got {number}")
        too_low = number <= low if low_open else number < low
        if too_low or number > high:
            bracket = "(" if low_open else "["
            raise self.fail(
                name, f"must be in {bracket}{low:g}, {high:g}]{_unit(unit)}, got {number:g}"
            )
        return number

    def integer(self, name: str, default: int | None = None, *, low: int, high: int) -> int:
        value, given = self._scalar(name, default, _is_integer, "an integer")
        if given and not low <= value <= high:
            raise self.fail(name, f"must be in [{low}, {high}], got {value}")
        return value

    def string(
        self, name: str, default: str | None = None, *, choices: tuple[str, ...] = ()
    ) -> str:
        value, given = self._scalar(name, default, _is_string, "a string")
        if given and choices and value not in choices:
            raise self.fail(name, f"must be one of {', '.join(choices)}; got {value!r}")
        return value

    def boolean(self, name: str, default: bool | None = None) -> bool:
        return self._scalar(name, default, _is_boolean, "true or false")[0]

    def numbers(self, name: str, *, length: int | None = None, unit: str = "") -> list[float]:
        if name not in self._data:
            raise self.fail(name, "missing")
        value = self._raw(name)
        if not isinstance(value, list) or not all(is_real(item) for item in value):
            raise self.fail(name, f"must be an array of numbers{_unit(unit)}")
        if length is not None and len(value) != length:
            raise self.fail(name, f"must have {length} numbers, got {len(value)}")
        floats = [float(item) for item in value]
        if not all(math.isfinite(item) for item in floats):
            raise self.fail(name, "must hold finite numbers")
        return floats

    def booleans(self, name: str) -> list[bool]:
        value = self._raw(name) if name in self._data else None
        if not isinstance(value, list) or not value or not all(isinstance(v, bool) for v in value):
            raise self.fail(name, "must be a non-empty array of true/false")
        return list(value)

    def strings(self, name: str, *, choices: tuple[str, ...] = ()) -> list[str]:
        value = self._raw(name) if name in self._data else None
        if not isinstance(value, list) or not all(isinstance(item, str) for item in value):
            raise self.fail(name, "must be an array of strings")
        for item in value:
            if choices and item not in choices:
                raise self.fail(name, f"entries must be among {', '.join(choices)}; got {item!r}")
        return list(value)

    def finish(self) -> None:
        """Reject keys that nothing read: a typo must not be silently ignored."""
        unknown = sorted(set(self._data) - self._seen)
        if unknown:
            raise self.fail(
                unknown[0],
                "unknown key" + (f" (also: {', '.join(unknown[1:])})" if unknown[1:] else ""),
            )


def _is_integer(value: object) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_string(value: object) -> TypeGuard[str]:
    return isinstance(value, str)


def _is_boolean(value: object) -> TypeGuard[bool]:
    return isinstance(value, bool)


def _unit(unit: str) -> str:
    return f" ({unit})" if unit else ""
