"""What SIGHUP applies and what it names as needing a restart (implementd.io.reload).

Closed-form: two configurations that differ in one known key each; the live case (SIGHUP to
an engaged daemon) is tests/test_reliability_signals.py."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import structlog

from implementd.core.geometry import ImplementGeometry
from implementd.formats.config import DaemonConfig
from implementd.io.reload import plan_reload, read_for_reload
from implementd.logs import LogLevel

HOE = {"hoe": ImplementGeometry(ts=-1.0, ty=0.0, name="hoe")}


def test_an_unchanged_file_changes_nothing(make_daemon_config: Callable[..., DaemonConfig]) -> None:
    config = make_daemon_config()
    plan = plan_reload(config, make_daemon_config(), {})
    assert plan.needs_restart == ()
    assert plan.applied == ()
    assert plan.config == config


def test_logging_and_presets_apply(make_daemon_config: Callable[..., DaemonConfig]) -> None:
    running = make_daemon_config()
    new = make_daemon_config(extra="[logging]\nsummary_interval = 7.5\n")
    plan = plan_reload(running, new, HOE)
    assert plan.applied == ("summary_interval",)
    assert plan.needs_restart == ()
    assert plan.config.summary_interval == 7.5
    assert plan.config.control == running.control
    assert dict(plan.presets) == HOE


@pytest.mark.parametrize(
    ("kwargs", "section"),
    [
        ({"rate": 40.0}, "control"),
        ({"law": "classical"}, "control"),
        ({"extra": "gnss_late = 0.3\n"}, "supervisor"),  # appended to [supervisor]
    ],
)
def test_other_changes_are_named_and_not_applied(
    make_daemon_config: Callable[..., DaemonConfig], kwargs: dict[str, object], section: str
) -> None:
    running = make_daemon_config()
    new = make_daemon_config(**kwargs)
    plan = plan_reload(running, new, {})
    assert section in plan.needs_restart
    assert getattr(plan.config, section) == getattr(running, section)


def test_read_for_reload_raises_what_the_loader_raises(
    make_daemon_config: Callable[..., DaemonConfig],
) -> None:
    config = make_daemon_config()
    assert config.source is not None
    text = config.source.read_text()
    config.source.write_text(text.replace("rate = 50.0", 'rate = "fast"'))
    with pytest.raises(ValueError, match=r"control\.rate"):
        read_for_reload(config.source)


def test_the_log_level_switch_drops_below_its_level() -> None:
    switch = LogLevel("warning")
    for level, kept in (("debug", False), ("info", False), ("warning", True), ("error", True)):
        event = {"event": "x", "level": level}
        if kept:
            assert switch(None, level, event) is event
        else:
            with pytest.raises(structlog.DropEvent):
                switch(None, level, event)
    switch.set("debug")
    assert switch(None, "debug", {"event": "x", "level": "debug"})
    with pytest.raises(ValueError, match="verbose"):
        switch.set("verbose")
    assert switch.name == "debug"


def test_logging_level_is_read_and_reloadable(
    make_daemon_config: Callable[..., DaemonConfig],
) -> None:
    running = make_daemon_config()
    assert running.log_level is None
    new = make_daemon_config(extra='[logging]\nlevel = "debug"\n')
    plan = plan_reload(running, new, {})
    assert plan.applied == ("log_level",)
    assert plan.config.log_level == "debug"
