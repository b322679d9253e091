"""Each settings range is declared once, on its domain type, and every format refuses alike.

``Range`` itself (closed forms and a property against ``Table.number``), then each shared key
at its declared bounds through every file reader that accepts it: the daemon configuration, the
persisted state, implement presets and scenarios (the control socket reads the same tables;
tests/test_control.py covers its refusals). A reader with a range of its own would disagree at
the bound.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import BacksteppingGains, ClassicalGains, ControlGeometry, Gains
from implementd.core.ranges import Range, positive_seconds, require_within
from implementd.errors import ConfigError
from implementd.formats.config import ControlConfig, parse_config
from implementd.formats.presets import load_preset
from implementd.formats.state import state_from_json
from implementd.formats.tomlread import Table
from implementd.sim.scenario import load_scenario

# -- Range -------------------------------------------------------------------------------------


def test_closed_range() -> None:
    r = Range(-20.0, 20.0, "m")
    assert -20.0 in r
    assert 20.0 in r
    assert 0 in r
    assert math.nextafter(20.0, math.inf) not in r
    assert math.nextafter(-20.0, -math.inf) not in r
    assert str(r) == "[-20, 20] m"


def test_low_open_range() -> None:
    r = Range(0.0, 10.0, "1/m", low_open=True)
    assert 0.0 not in r
    assert 5e-324 in r
    assert 10.0 in r
    assert str(r) == "(0, 10] 1/m"
    assert str(Range(1.0, 2.0)) == "[1, 2]"


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, True, "1", None])
def test_non_finite_values_and_non_numbers_are_never_in_a_range(value: object) -> None:
    assert value not in Range(-math.inf, math.inf)
    assert value not in Range(-1e300, 1e300)


@pytest.mark.parametrize(("low", "high"), [(1.0, 1.0), (2.0, 1.0), (math.nan, 1.0)])
def test_empty_ranges_are_refused(low: float, high: float) -> None:
    with pytest.raises(ValueError, match="low < high"):
        Range(low, high)


@given(
    low=st.floats(-1e6, 1e6),
    width=st.floats(1e-6, 1e6),
    low_open=st.booleans(),
    value=st.floats(allow_nan=True, allow_infinity=True),
)
def test_table_number_accepts_exactly_the_range(
    low: float, width: float, low_open: bool, value: float
) -> None:
    r = Range(low, low + width, "m", low_open=low_open)
    table = Table({"x": value}, "t")
    if value in r:
        assert table.number("x", within=r) == value
    else:
        with pytest.raises(ConfigError) as info:
            table.number("x", within=r)
        assert info.value.key == "t.x"
        if math.isfinite(value):
            assert f"must be in {str(r).replace(' m', '')} (m)" in info.value.reason


# -- one declaration, every reader ---------------------------------------------------------------

GAIN_KEYS = ("k_y", "k_theta", "kp", "kd")


def test_the_declarations() -> None:
    assert dict(Gains.RANGES) == {**BacksteppingGains.RANGES, **ClassicalGains.RANGES}
    assert tuple(Gains.RANGES) == GAIN_KEYS
    assert all(r.low == 0.0 and r.low_open for r in Gains.RANGES.values())
    assert set(ImplementGeometry.RANGES) == {"ts", "ty"}
    assert set(ControlGeometry.RANGES) == {"wheelbase"}
    assert set(ControlConfig.RANGES) == {"rate", "min_damping"}


def _bounds(r: Range) -> list[tuple[float, bool]]:
    """(value, accepted) at and just beyond both ends."""
    # just above an open low end (not the next float: a gain of 5e-324 underflows the matched
    # classical gains, a refusal of its own)
    low_inside = r.low + 1e-9 * (r.high - r.low) if r.low_open else r.low
    return [
        (low_inside, True),
        (r.high, True),
        (math.nextafter(r.low, -math.inf) if not r.low_open else r.low, False),
        (math.nextafter(r.high, math.inf), False),
    ]


def _config(tables: dict[str, dict[str, Any]]) -> None:
    root = Table(tables, "")
    parse_config(root, Path("/nonexistent"))
    root.finish()


def _state(gains: dict[str, float], ts: float = -2.5, ty: float = -0.5) -> None:
    state_from_json(
        json.dumps(
            {
                "format": "implementd-state",
                "version": 1,
                "law": "backstepping",
                "gains": {"k_y": 0.21, "k_theta": 0.63, "kp": 0.1323, "kd": 0.63, **gains},
                "implement": {"name": "x", "description": "", "ts": ts, "ty": ty},
            }
        )
    )


def _accepts(read: Any, *args: Any) -> bool:
    try:
        read(*args)
    except ConfigError:
        return False
    return True


@pytest.mark.parametrize("key", GAIN_KEYS)
def test_gains_bounds_in_config_and_state(key: str) -> None:
    for value, accepted in _bounds(Gains.RANGES[key]):
        # classical gains default to the backstepping match: give both so only `key` varies.
        # The range alone is under test: Ts = 0 and no damping margin keep every positive gain
        # stable (core.stability), so the stability check refuses none of them.
        control = {"kp": 0.1323, "kd": 0.63, "min_damping": 0.0, key: value}
        tables = {"control": control, "implement": {"ts": 0.0}}
        assert _accepts(_config, tables) is accepted, (key, value)
        assert _accepts(_state, {key: value}) is accepted, (key, value)


@pytest.mark.parametrize("key", ["ts", "ty"])
def test_implement_bounds_in_config_state_presets_and_scenarios(key: str, tmp_path: Path) -> None:
    for value, accepted in _bounds(ImplementGeometry.RANGES[key]):
        other = {"ts": -2.5, "ty": -0.5}
        # The range alone is under test: classical's loop does not contain Ts (core.stability),
        # so no Ts is refused for stability (backstepping's would be beyond -1/k_y).
        classical = {"law": "classical"}
        tables = {"control": classical, "implement": {**other, key: value}}
        assert _accepts(_config, tables) is accepted, value
        assert _accepts(_state, {}, *{**other, key: value}.values()) is accepted, value
        preset = tmp_path / "x.toml"
        fields = {**other, key: value}
        body = "".join(f"{k} = {v!r}\n" for k, v in fields.items())
        preset.write_text(f'name = "x"\ndescription = ""\n{body}')
        assert _accepts(load_preset, preset) is accepted, value
        scenario = tmp_path / "s.toml"
        scenario.write_text(
            'name = "s"\n[path]\nspacing = 0.1\n[[path.segments]]\nname = "L"\nkind = "straight"\n'
            f"length = 50.0\n[implement]\n{key} = {value!r}\n"
            '[[runs]]\nlaw = "classical"\n'
        )
        assert _accepts(load_scenario, scenario) is accepted, value


def test_wheelbase_and_rate_bounds_in_config_and_scenarios(tmp_path: Path) -> None:
    scenario = tmp_path / "s.toml"
    for table, key, r in (
        ("vehicle", "wheelbase", ControlGeometry.RANGES["wheelbase"]),
        ("control", "rate", ControlConfig.RANGES["rate"]),
    ):
        for value, accepted in _bounds(r):
            assert _accepts(_config, {table: {key: value}}) is accepted, (key, value)
            scenario.write_text(
                'name = "s"\n[path]\nspacing = 0.1\n[[path.segments]]\nname = "L"\n'
                f'kind = "straight"\nlength = 50.0\n[{table}]\n{key} = {value!r}\n'
            )
            assert _accepts(load_scenario, scenario) is accepted, (key, value)


def test_require_within_accepts_the_closed_interval_and_names_the_key() -> None:
    require_within("a.b", 0.0, 0.0, 1.0)
    require_within("a.b", 1.0, 0.0, 1.0)
    with pytest.raises(ConfigError, match=r"a\.b.*must be within \[0, 1\], got 1\.5"):
        require_within("a.b", 1.5, 0.0, 1.0)
    with pytest.raises(ConfigError, match=r"must be within \[0, 1\] \(SI\), got nan"):
        require_within("a.b", math.nan, 0.0, 1.0, unit="SI")


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_require_within_agrees_with_a_closed_range(value: float) -> None:
    inside = value in Range(-2.0, 3.0)
    try:
        require_within("k", value, -2.0, 3.0)
    except ConfigError:
        assert not inside
    else:
        assert inside


def test_positive_seconds_takes_finite_positive_numbers_only() -> None:
    assert positive_seconds("can.reopen_max", 2) == 2.0
    assert isinstance(positive_seconds("k", 2), float)
    for bad, reason in (
        (True, "a number of seconds"),
        ("1", "a number of seconds"),
        (0.0, "> 0"),
        (-1.0, "> 0"),
        (math.inf, "> 0"),
        (math.nan, "> 0"),
    ):
        with pytest.raises(ConfigError, match=r"can\.reopen_max.*" + reason):
            positive_seconds("can.reopen_max", bad)
