"""``implementd audit``: every command in a telemetry file recomputed from its logged inputs.

The daemon's file comes from a real closed loop (a Connection fed real NMEA bytes and CAN frames,
tests/test_io_telemetry_writer.py's ``closed_loop``), the simulator's from ``implementd sim
--out``; both must audit to 0, and a changed row must not. The sidecar records the settings at
the start and every run-time change with its time.
"""

from __future__ import annotations

import csv
import io
import json
import math
import subprocess
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path as FilePath

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_io_telemetry_writer import closed_loop, numbered_row, run, writer
from test_supervisor import ACTIONS, TH, _inputs

from implementd.cli import main
from implementd.core.audit import (
    AuditTally,
    LawRecord,
    SupervisorColumns,
    audit_record,
    supervisor_mismatch,
)
from implementd.core.connection import Connection
from implementd.core.controller import ControlSettings, TickResult, evaluate_law
from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import (
    BacksteppingGains,
    CannotCommand,
    Deviation,
    Gains,
    LawName,
    Measurement,
    SteeringLimits,
)
from implementd.core.predictive import CurvaturePreview
from implementd.core.sliding_laws import SlidingAngles
from implementd.core.supervisor import CommandKind, Supervisor
from implementd.formats.audit import (
    LAW_HEADER,
    LawColumns,
    LawRecordReader,
    format_preview,
    parse_preview,
)
from implementd.formats.telemetry import first_fault, meta_path, read_telemetry

pytestmark = pytest.mark.timeout(120)

REPO = FilePath(__file__).resolve().parents[1]


def audit(*args: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str], str]:
    code = main(["audit", *args])
    captured = capsys.readouterr()
    return code, captured.out.splitlines(), captured.err


def rows_of(file: FilePath) -> tuple[list[str], list[list[str]]]:
    with file.open(encoding="utf-8", newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader)
        return header, list(reader)


def write_rows(file: FilePath, header: list[str], rows: list[list[str]]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    file.write_text(buffer.getvalue(), encoding="utf-8")


def engaged_row(file: FilePath) -> tuple[list[str], list[list[str]], dict[str, int], int]:
    """The file's header, rows, column indices and the index of a row whose law commanded
    (not saturated) while engaged, mid-file."""
    header, rows = rows_of(file)
    col = {name: i for i, name in enumerate(header)}
    candidates = [
        k
        for k, row in enumerate(rows)
        if row[col["command_kind"]] == "law" and row[col["law_saturated"]] == "0"
    ]
    assert len(candidates) > 100
    return header, rows, col, candidates[len(candidates) // 2]


# ---- the daemon's file ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def daemon_run(tmp_path_factory: pytest.TempPathFactory) -> FilePath:
    """A daemon closed loop whose operator changes k_y at 6 s and the implement at 12 s."""
    tmp_path = tmp_path_factory.mktemp("daemon")

    def operator(core: Connection, t: float) -> None:
        current = core.settings
        if t == pytest.approx(6.0):
            gains = replace(current.gains, backstepping=BacksteppingGains(k_y=0.18, k_theta=0.63))
            core.apply_settings(replace(current, gains=gains))
        if t == pytest.approx(12.0):
            core.apply_settings(
                current.with_implement(ImplementGeometry(ts=-2.0, ty=-0.4, name="shorter"))
            )

    file, _ = closed_loop(tmp_path, during=operator)
    return file


def test_daemon_telemetry_from_a_real_run_audits_to_zero(
    daemon_run: FilePath, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = audit(str(daemon_run), capsys=capsys)
    assert (code, err) == (0, "")
    assert out[-1] == "largest discrepancy: 0 rad"
    telemetry = read_telemetry(daemon_run)
    assert f"{len(telemetry)} rows: {len(telemetry)} law evaluations recomputed" in out[0]
    assert "(backstepping " in out[0]
    # The rows carry the settings in force: both gains and both implements appear.
    assert set(telemetry.extra["k_y"]) == {"0.21", "0.18"}
    assert set(telemetry.extra["ts"]) == {"-2.5", "-2.0"}
    assert "formula" in telemetry.extra["law_y_t_source"]
    assert any(line.startswith("delta_cmd compared with law_angle on ") for line in out)


def test_sidecar_records_the_start_and_every_run_time_change(daemon_run: FilePath) -> None:
    meta = json.loads(meta_path(daemon_run).read_text(encoding="utf-8"))
    start = meta["settings"]
    assert start["t"] == 0.0
    assert (start["law"], start["k_y"], start["ts"], start["ty"]) == (
        "backstepping",
        0.21,
        -2.5,
        -0.5,
    )
    assert start["path"] == "path"
    assert start["path_length"] > 10.0
    assert meta["changes"] == [
        {"t": 6.0, "k_y": 0.18},
        {"t": 12.0, "implement": "shorter", "ts": -2.0, "ty": -0.4},
    ]
    # Each change is stamped with the t of the first row computed with it.
    telemetry = read_telemetry(daemon_run)
    t = telemetry.columns["t"]
    for change, key, text in ((0, "k_y", "0.18"), (1, "ts", "-2.0")):
        first = telemetry.extra[key].index(text)
        assert t[first] == pytest.approx(meta["changes"][change]["t"], abs=1e-4)


def test_a_tampered_row_is_found_and_named(
    daemon_run: FilePath, tmp_path: FilePath, capsys: pytest.CaptureFixture[str]
) -> None:
    header, rows, col, k = engaged_row(daemon_run)
    line = k + 2
    changes: list[tuple[str, Callable[[str], str]]] = [
        ("law_angle", lambda v: repr(float(v) + 1e-6)),  # the output
        ("law_y", lambda v: repr(float(v) + 0.01)),  # an input
        ("k_theta", lambda v: "0.7"),  # a gain
        ("law_refusal", lambda v: "alpha-singular"),  # the reason
        ("law_y_t", lambda v: repr(float(v) - 0.02)),  # the y_T the law used
    ]
    for name, change in changes:
        tampered = [list(row) for row in rows]
        tampered[k][col[name]] = change(tampered[k][col[name]])
        file = tmp_path / f"{name}.csv"
        write_rows(file, header, tampered)
        code, out, err = audit(str(file), capsys=capsys)
        assert code == 1, (name, out, err)
        assert out[-1].startswith("largest discrepancy: "), name
        assert f"at line {line} " in out[-1], (name, out[-1])
        assert out[-2] == "1 rows over the tolerance 1e-09 rad", name
    # The sent command too: delta_cmd is checked against the law's angle.
    tampered = [list(row) for row in rows]
    tampered[k][col["delta_cmd"]] = f"{float(rows[k][col['delta_cmd']]) + 0.001:.6f}"
    file = tmp_path / "delta_cmd.csv"
    write_rows(file, header, tampered)
    code, out, _ = audit(str(file), capsys=capsys)
    assert code == 1
    assert f"at line {line} " in out[-1]
    assert "delta_cmd" in out[-1]
    # A tolerance above the change accepts it, and still prints the figure last.
    code, out, _ = audit(str(file), "--tolerance", "0.01", capsys=capsys)
    assert code == 0
    assert out[-1].startswith("largest discrepancy: 0.000999")


def test_rows_and_sidecar_must_agree_on_the_settings(
    daemon_run: FilePath, tmp_path: FilePath, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, _ = audit(str(daemon_run), capsys=capsys)
    assert code == 0
    assert "sidecar: the settings at the start and 2 run-time changes" in "\n".join(out)
    meta = json.loads(meta_path(daemon_run).read_text(encoding="utf-8"))
    file = tmp_path / "telemetry.csv"
    file.write_bytes(daemon_run.read_bytes())
    for forged, detail in (
        ({**meta, "changes": [{"t": 6.0, "k_y": 0.19}, meta["changes"][1]]}, "k_y"),
        ({**meta, "changes": meta["changes"][1:]}, "k_y"),  # a change left out
        ({**meta, "settings": {**meta["settings"], "law": "classical"}}, "law"),
    ):
        meta_path(file).write_text(json.dumps(forged), encoding="utf-8")
        code, out, _ = audit(str(file), capsys=capsys)
        assert code == 1
        assert f"the row's {detail} " in out[-1]
        assert "is not the sidecar's" in out[-1]
    meta_path(file).write_text(json.dumps({**meta, "changes": [{"k_y": 0.2}]}), encoding="utf-8")
    code, _, err = audit(str(file), capsys=capsys)
    assert code == 2
    assert "every change needs a numeric t" in err


def test_malformed_files_exit_2_with_one_line(
    daemon_run: FilePath, tmp_path: FilePath, capsys: pytest.CaptureFixture[str]
) -> None:
    header, rows, col, k = engaged_row(daemon_run)
    cases: dict[str, tuple[list[str], list[list[str]]]] = {}
    bad = [list(row) for row in rows]
    bad[k][col["law_theta"]] = "zero"
    cases["not a number"] = (header, bad)
    bad = [list(row) for row in rows]
    bad[k][col["law"]] = "pid"
    cases["'pid' is not a valid LawName"] = (header, bad)
    bad = [list(row) for row in rows]
    bad[k][col["wheelbase"]] = "-1"
    cases["settings do not read"] = (header, bad)
    base = len(header) - len(LAW_HEADER)
    cases["no law columns"] = (header[:base], [row[:base] for row in rows])
    for expected, (h, r) in cases.items():
        file = tmp_path / "bad.csv"
        write_rows(file, h, r)
        code, _, err = audit(str(file), capsys=capsys)
        assert code == 2, expected
        assert len(err.splitlines()) == 1, err
        assert expected in err, (expected, err)
        assert "Traceback" not in err
    code, _, err = audit(str(tmp_path / "missing.csv"), capsys=capsys)
    assert code == 2
    assert "cannot be read" in err


def test_tolerance_must_be_a_finite_non_negative_number(
    daemon_run: FilePath, capsys: pytest.CaptureFixture[str]
) -> None:
    for text in ("nan", "-1", "x"):
        with pytest.raises(SystemExit) as info:
            main(["audit", str(daemon_run), "--tolerance", text])
        assert info.value.code == 2
        assert "--tolerance" in capsys.readouterr().err


@pytest.mark.slow
def test_predictive_daemon_run_audits_to_zero_from_its_logged_preview(
    tmp_path: FilePath, capsys: pytest.CaptureFixture[str]
) -> None:
    file, _ = closed_loop(tmp_path, law="predictive")
    code, out, _ = audit(str(file), capsys=capsys)
    assert code == 0
    assert "(predictive " in out[0]
    assert out[-1] == "largest discrepancy: 0 rad"
    header, rows, col, k = engaged_row(file)
    preview = rows[k][col["law_preview"]].split(";")
    ahead = len(preview) // 2  # a curvature sample ahead of T, which the law integrates
    preview[ahead] = repr(float(preview[ahead].split("*")[0]) + 0.01)
    rows[k][col["law_preview"]] = ";".join(preview)
    write_rows(tmp_path / "tampered.csv", header, rows)
    code, out, _ = audit(str(tmp_path / "tampered.csv"), capsys=capsys)
    assert code == 1
    assert f"at line {k + 2} " in out[-1]


# ---- the simulator's file --------------------------------------------------------------------


def test_simulator_output_audits_to_zero_and_keeps_the_truth(
    tmp_path: FilePath, capsys: pytest.CaptureFixture[str]
) -> None:
    file = tmp_path / "slope.csv"
    scenario = REPO / "config" / "scenarios" / "paper-field-slope.toml"
    code = main(
        [
            "sim",
            str(scenario),
            "--law",
            "desired-deviation",
            "--slip-compensation",
            "--out",
            str(file),
        ]
    )
    assert code == 0
    capsys.readouterr()
    code, out, err = audit(str(file), capsys=capsys)
    assert (code, err) == (0, "")
    assert out[-1] == "largest discrepancy: 0 rad"
    telemetry = read_telemetry(file)
    # Truth and the law's view side by side: the true sliding angle, the estimate the law
    # compensated, O's true lateral error and the one the law saw.
    active = [k for k, v in enumerate(telemetry.extra["compensation"]) if v == "active"]
    assert len(active) > 0.9 * len(telemetry)
    k = active[len(active) // 2]
    true_beta = float(telemetry.extra["true_beta_rear"][k])
    used_beta = float(telemetry.extra["law_beta_rear"][k])
    assert true_beta != 0.0
    assert used_beta == pytest.approx(true_beta, abs=0.02)
    law_y = float(telemetry.extra["law_y"][k])
    assert law_y == pytest.approx(telemetry.columns["lat_err"][k], abs=0.05)
    meta = json.loads(meta_path(file).read_text(encoding="utf-8"))
    assert meta["settings"]["law"] == "desired-deviation"
    assert meta["settings"]["slip_compensation"] is True


# ---- the supervisor's columns ------------------------------------------------------------------


def test_rows_contradicting_the_supervisor_are_found_and_named(
    daemon_run: FilePath, tmp_path: FilePath, capsys: pytest.CaptureFixture[str]
) -> None:
    header, rows, col, k = engaged_row(daemon_run)
    code, out, _ = audit(str(daemon_run), capsys=capsys)
    assert code == 0
    assert any(f"the supervisor's contract on {len(rows)} rows" in line for line in out)
    changes = {
        "ready while commanding": {"mode": "ready"},
        "a fault while engaged": {"fault": "gnss_stale"},
        "faulted but commanding": {"mode": "fault", "fault": "gnss_stale"},
        "disabled but sent": {"command_kind": "disabled"},
        "not a mode": {"mode": "armed"},
        "not a fault": {"fault": "gremlins"},
    }
    for name, change in changes.items():
        tampered = [list(row) for row in rows]
        for column, value in change.items():
            tampered[k][col[column]] = value
        file = tmp_path / f"{name.replace(' ', '-')}.csv"
        write_rows(file, header, tampered)
        code, out, _ = audit(str(file), capsys=capsys)
        assert code == 1, (name, out)
        assert out[-1].startswith(f"largest discrepancy: inf rad at line {k + 2} "), (name, out)
        assert out[-2] == "1 rows over the tolerance 1e-09 rad", name
    # A row without a law evaluation (law_y empty) is checked too: engaged but disabled.
    tampered = [list(row) for row in rows]
    tampered[k][col["law_y"]] = ""
    tampered[k][col["command_kind"]] = "disabled"
    write_rows(tmp_path / "no-law.csv", header, tampered)
    code, out, _ = audit(str(tmp_path / "no-law.csv"), capsys=capsys)
    assert code == 1
    assert any(line.endswith(", 1 rows without one") for line in out)
    assert out[-1] == (
        f"largest discrepancy: inf rad at line {k + 2} (t {float(rows[k][col['t']]):.4f} s): "
        "command_kind disabled in mode engaged: engaged always commands (law or hold), "
        "no other mode does"
    )


def test_a_file_without_supervisor_columns_is_audited_and_says_so(
    tmp_path: FilePath, capsys: pytest.CaptureFixture[str]
) -> None:
    # A simulator file written before the mode/fault columns: its law columns still audit.
    file = tmp_path / "run.csv"
    scenario = REPO / "config" / "scenarios" / "live-short.toml"
    main(["sim", str(scenario), "--law", "backstepping", "--out", str(file)])
    capsys.readouterr()
    header, rows = rows_of(file)
    keep = [i for i, name in enumerate(header) if name not in ("mode", "fault")]
    old = tmp_path / "old.csv"
    write_rows(old, [header[i] for i in keep], [[row[i] for i in keep] for row in rows])
    code, out, _ = audit(str(old), capsys=capsys)
    assert code == 0
    assert "no mode/fault columns (a file written before they were logged): not checked" in out
    assert out[-1] == "largest discrepancy: 0 rad"


@settings(max_examples=300, deadline=None)
@given(actions=ACTIONS)
def test_every_decision_of_the_supervisor_passes_the_check(
    actions: list[tuple[str, float, dict[str, object]]],
) -> None:
    # Soundness: whatever the inputs and requests, no decision the supervisor makes is called a
    # contradiction (rows written as the daemon writes them: the first root fault, delta_cmd
    # filled when enabled).
    sup = Supervisor()
    clock = 0.0
    for kind, dt, overrides in [("step", 0.0, {}), ("step", TH.fix_debounce, {}), *actions]:
        now = clock + dt
        if math.isfinite(now):
            clock = now
        if kind == "engage":
            sup.request_engage(now)
        elif kind == "disengage":
            sup.request_disengage(now)
        else:
            d = sup.step(_inputs(now, overrides), now)
            row = SupervisorColumns(d.mode.value, first_fault(d.faults), d.command.value, d.enabled)
            assert supervisor_mismatch(row) == "", (d, row)


def test_the_supervisor_check_closed_form() -> None:
    law, hold, off = CommandKind.LAW.value, CommandKind.HOLD.value, CommandKind.DISABLED.value
    ok = [
        ("engaged", "", law, True),
        ("engaged", "", hold, True),
        ("ready", "", off, False),
        ("standby", "h5_violated", off, False),
        ("fault", "", off, False),  # held in FAULT after the cause cleared
        ("fault", "gnss_stale", off, False),
    ]
    for mode, fault, kind, sent in ok:
        assert supervisor_mismatch(SupervisorColumns(mode, fault, kind, sent)) == ""
    bad = {
        ("ready", "", law, True): "no other mode does",
        ("engaged", "", off, False): "engaged always commands",
        ("engaged", "off_path", law, True): "which has none",
        ("ready", "no_path", off, False): "which has none",
        ("standby", "", off, False): "it would be ready",
        ("fault", "gnss_stale", off, True): "delta_cmd filled on a disabled tick",
        ("engaged", "", hold, False): "delta_cmd empty on a hold tick",
        ("engaged", "", "measured", True): "is not law, hold or disabled",
    }
    for (mode, fault, kind, sent), words in bad.items():
        assert words in supervisor_mismatch(SupervisorColumns(mode, fault, kind, sent))


def test_audit_imports_nothing_heavy_to_build_its_parser() -> None:
    code = (
        "import sys; from implementd.cli import build_parser; build_parser(); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numpy', 'scipy', 'can')))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert result.stdout.strip() == "[]"


# ---- the records, unit by unit ----------------------------------------------------------------


def control_settings(law: LawName = LawName.BACKSTEPPING) -> ControlSettings:
    return ControlSettings(
        law=law,
        gains=Gains.paper(),
        wheelbase=1.2,
        implement=ImplementGeometry(ts=-2.5, ty=-0.5),
        limits=SteeringLimits(max_angle=math.radians(30.0)),
    )


def round_trip(
    cs: ControlSettings,
    dev: Deviation,
    meas: Measurement,
    sliding: SlidingAngles | None,
    preview: CurvaturePreview | None = None,
) -> LawRecord:
    """A law evaluation (as the controller makes it) formatted into the law columns and read
    back."""
    command = evaluate_law(cs, cs.geometry, dev, meas, preview, sliding)
    result = TickResult(None, None, dev, command, sliding, measurement=meas, preview=preview)
    text = LawColumns()(cs, result, "law")
    fields = next(csv.reader(io.StringIO(text)))
    record = LawRecordReader()(dict(zip(LAW_HEADER, fields, strict=True)), "x:2")
    assert record is not None
    return record


@settings(max_examples=200, deadline=None)
@given(
    law=st.sampled_from(
        [LawName.CLASSICAL, LawName.DESIRED_DEVIATION, LawName.LINE_SHIFT, LawName.BACKSTEPPING]
    ),
    y=st.floats(-3.0, 3.0),
    theta=st.floats(-3.2, 3.2),
    c=st.floats(-0.5, 0.5),
    dc=st.floats(-0.1, 0.1),
    v=st.floats(-1.0, 5.0),
    delta=st.floats(-0.6, 0.6),
    beta=st.one_of(st.none(), st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3))),
    exact=st.one_of(st.none(), st.floats(-5.0, 5.0)),
)
def test_any_law_evaluation_round_trips_and_audits_to_zero(
    law: LawName,
    y: float,
    theta: float,
    c: float,
    dc: float,
    v: float,
    delta: float,
    beta: tuple[float, float] | None,
    exact: float | None,
) -> None:
    sliding = None if beta is None else SlidingAngles(*beta)
    record = round_trip(
        control_settings(law), Deviation(y, theta, c, dc, exact), Measurement(v, delta), sliding
    )
    verdict = audit_record(record)
    assert verdict.recomputed
    assert verdict.discrepancy == 0.0, verdict.detail


@settings(max_examples=60, deadline=None)
@given(
    y=st.floats(-1.0, 1.0),
    theta=st.floats(-0.5, 0.5),
    curvatures=st.lists(st.floats(-0.2, 0.2), min_size=2, max_size=120),
    start=st.floats(-8.0, 0.0),
    last=st.one_of(st.none(), st.floats(-0.5, 0.5)),
    beta=st.one_of(st.none(), st.tuples(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2))),
)
def test_predictive_evaluations_round_trip_with_their_preview(
    y: float,
    theta: float,
    curvatures: list[float],
    start: float,
    last: float | None,
    beta: tuple[float, float] | None,
) -> None:
    preview = CurvaturePreview(start, 0.25, tuple(curvatures), last)
    sliding = None if beta is None else SlidingAngles(*beta)
    cs = control_settings(LawName.PREDICTIVE)
    record = round_trip(
        cs, Deviation(y, theta, curvatures[0]), Measurement(1.5, 0.05), sliding, preview
    )
    assert record.preview == preview
    verdict = audit_record(record)
    assert verdict.recomputed
    assert verdict.discrepancy == 0.0, verdict.detail


def test_a_refusal_is_logged_with_its_reason_and_audited() -> None:
    record = round_trip(control_settings(), Deviation(0.1, 0.0, 0.0), Measurement(0.01, 0.0), None)
    assert record.refusal is CannotCommand.SPEED_TOO_LOW
    assert (record.angle, record.unsaturated) == (None, None)
    assert audit_record(record).discrepancy == 0.0
    # A command logged where the law refuses is a mismatch.
    forged = replace(record, refusal=None, angle=0.1, unsaturated=0.1)
    verdict = audit_record(forged)
    assert verdict.discrepancy == math.inf
    assert verdict.detail.startswith("law_refusal")


def test_non_finite_inputs_are_logged_as_the_law_got_them() -> None:
    record = round_trip(
        control_settings(), Deviation(math.nan, 0.0, 0.0), Measurement(1.0, 0.0), None
    )
    assert math.isnan(record.deviation.lateral)
    assert record.refusal is CannotCommand.NON_FINITE_INPUT
    assert audit_record(record).discrepancy == 0.0


def test_mpc_rows_are_not_recomputed_but_their_saturation_is_checked() -> None:
    cs = control_settings(LawName.MPC)
    base = round_trip(control_settings(), Deviation(0.1, 0.0, 0.0), Measurement(1.0, 0.0), None)
    record = replace(base, settings=cs, angle=0.5, unsaturated=0.6, saturated=True)
    limit = cs.limits.max_angle
    verdict = audit_record(replace(record, angle=limit))
    assert not verdict.recomputed
    assert verdict.discrepancy == 0.0
    assert audit_record(record).discrepancy == pytest.approx(abs(limit - 0.5))
    tally = AuditTally(1e-9)
    tally.add(replace(record, angle=limit), None, 2, 0.0)
    assert tally.not_recomputed == {"mpc": 1}


def test_preview_is_run_length_encoded_and_reads_back() -> None:
    preview = CurvaturePreview(-5.25, 0.25, (0.0, 0.0, 0.0, 0.1, 0.1, 1 / 3, 0.0), 0.01)
    text = format_preview(preview)
    assert text == "-5.25;0.25;0.01;0.0*3;0.1*2;0.3333333333333333;0.0"
    assert parse_preview(text, "x:2") == preview


def test_a_change_rewrites_the_sidecar_with_the_next_flush_and_survives_rotation(
    tmp_path: FilePath,
) -> None:
    file = tmp_path / "t.csv"

    async def body() -> None:
        w = writer(file, max_bytes=4096, backups=1, meta={"label": "x"})
        w.write(numbered_row(0), "ready", "", now=0.0)
        await w.flush()
        assert "changes" not in json.loads(meta_path(file).read_text(encoding="utf-8"))
        w.record_change(1.23456, {"k_y": 0.18})
        w.record_change(2.0, {})  # nothing changed: no entry
        await w.flush()  # no rows queued: the sidecar alone is rewritten
        meta = json.loads(meta_path(file).read_text(encoding="utf-8"))
        assert meta["changes"] == [{"t": 1.2346, "k_y": 0.18}]
        assert meta["label"] == "x"
        for k in range(1, 80):  # past max_bytes: the file rotates
            w.write(numbered_row(k), "ready", "", now=0.0)
        await w.close()
        assert w.stats["rotations"] >= 1

    run(body)
    for part in (file, file.with_name("t.csv.1")):
        meta = json.loads(meta_path(part).read_text(encoding="utf-8"))
        assert meta["changes"] == [{"t": 1.2346, "k_y": 0.18}], part
    assert not list(tmp_path.glob("*.tmp"))
