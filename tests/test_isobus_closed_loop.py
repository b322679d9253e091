"""The daemon's connection steering the simulated tractor over ISOBUS, closed loop, in stepped time.

The same harness drives the paper field twice, once through the DBC contract (the simulated ECU)
and once through ISO 11783-7 guidance (the simulated tractor: address claim, Guidance System
Command every 100 ms, Guidance Machine Status as the steering measurement), each frame handed
across as a real ``can.Message``. Time is stepped (100 Hz plant, 50 Hz daemon), so the result
does not depend on the machine's load; the live demo (``implementd demo --protocol isobus``)
does the same in real time over a pty and python-can. Expected: the implement error of the
ISOBUS run matches the DBC run's (the link's 100 ms period and 0.25 km^-1 resolution cost a few
millimetres at the p95), and the supervisor is never tripped.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import write_scenario_config

from implementd.core.connection import Connection
from implementd.core.inputs import VehicleProtocol
from implementd.core.supervisor import Mode
from implementd.formats.config import load_config
from implementd.io.daemon import isobus_vehicle
from implementd.io.dbc_file import load_protocol
from implementd.io.files import load_path
from implementd.protocol.can import DbcVehicle
from implementd.sim.demo import DEFAULT_DATUM, write_path_csv
from implementd.sim.offline import error_stats
from implementd.sim.peer import PeerSettings, VehicleSide
from implementd.sim.plant import SimulatedPlant
from implementd.sim.scenario import load_scenario
from implementd.sim.tractor import TractorSettings, TractorSide

REPO = Path(__file__).resolve().parents[1]
PHYSICS = 100.0
SPEED = 2.0


def drive(protocol: str, workdir: Path) -> tuple[np.ndarray, set[str], int]:
    scenario = load_scenario(REPO / "config" / "scenarios" / "paper-field.toml")
    scenario = replace(scenario, speed=SPEED)
    run = next(r for r in scenario.runs if r.law.value == "backstepping")
    workdir.mkdir(parents=True, exist_ok=True)
    path_file = workdir / "path.csv"
    datum = scenario.path.datum or DEFAULT_DATUM
    write_path_csv(scenario.path, path_file, datum)
    config_file = workdir / "implementd.toml"
    write_scenario_config(config_file, path_file, scenario, run, protocol)
    config = load_config(config_file)
    assert config.path.file is not None
    path = load_path(config.path.file, spacing=config.path.spacing, smoothing_length=0.0)
    dbc = load_protocol(REPO / "dbc" / "implementd.dbc")
    vehicle: VehicleProtocol = (
        isobus_vehicle(config) if protocol == "isobus" else DbcVehicle(dbc, status_rate=10.0)
    )
    conn = Connection(config, vehicle, path)
    peer = PeerSettings(
        datum=datum,
        antenna=scenario.sensors.antenna,
        encoder_rate=100.0,
        speed_rate=50.0,
        ecu_rate=20.0,
    )
    model = scenario.vehicle
    side: VehicleSide = (
        TractorSide(
            dbc,
            peer,
            TractorSettings(wheelbase=model.wheelbase, max_steering_angle=model.max_steering_angle),
        )
        if protocol == "isobus"
        else VehicleSide(dbc, peer)
    )
    plant = SimulatedPlant(scenario, run, side, speed=SPEED)
    faults: set[str] = set()
    engaged_at: float | None = None
    ticks_per_control = round(PHYSICS / scenario.control_rate)
    step = 0
    t = 0.0
    while step < int(200 * PHYSICS):
        t = step / PHYSICS
        result = plant.tick(t, t)
        out = result.output
        if out.nmea:
            conn.on_gnss_bytes(out.nmea, t)
        for msg in out.messages:
            conn.on_can_frame(msg, t)
        if step % ticks_per_control == 0:
            snap = conn.tick(t)
            for msg in snap.frames:
                side.on_frame(msg, t)
            if engaged_at is None and snap.mode is Mode.READY:
                assert conn.request_engage(t).accepted
                engaged_at = t
            elif engaged_at is not None:
                faults.update(f.value for f in snap.faults)
                assert snap.mode is Mode.ENGAGED, (protocol, t, sorted(snap.faults))
        if result.end is not None:
            break
        plant.advance(1.0 / PHYSICS)
        step += 1
    assert engaged_at is not None, protocol
    assert engaged_at < 5.0, protocol
    assert result.end == "path end", protocol
    errors = np.asarray([row.tool_err for row in plant.rows if row.tool_err is not None])
    return errors, faults, plant.disengagements


@pytest.mark.slow
def test_isobus_drives_the_paper_field_like_the_dbc(tmp_path: Path) -> None:
    dbc_errors, dbc_faults, _ = drive("dbc", tmp_path / "dbc")
    iso_errors, iso_faults, disengagements = drive("isobus", tmp_path / "isobus")
    assert not dbc_faults
    assert not iso_faults
    assert disengagements == 0
    dbc, iso = error_stats(dbc_errors), error_stats(iso_errors)
    # the same run: median within 5 mm, p95 and max within 3 cm of the DBC's
    assert abs(iso.median - dbc.median) < 0.005, (iso, dbc)
    assert abs(iso.p95 - dbc.p95) < 0.03, (iso, dbc)
    assert abs(iso.max - dbc.max) < 0.03, (iso, dbc)
