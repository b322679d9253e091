"""systemd files: required directives, cross-checks with the example config, and systemd's own
parsers (systemd-analyze verify / security, systemd-sysusers, systemd-tmpfiles) when present."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from implementd.formats.config import load_config

ROOT = Path(__file__).resolve().parents[1]
UNITS = ROOT / "systemd"
SERVICE = UNITS / "implementd.service"
ONESHOT = UNITS / "implementd-can0.service"
NETWORK = UNITS / "80-implementd-can0.network"
SYSUSERS = UNITS / "implementd.sysusers.conf"
TMPFILES = UNITS / "implementd.tmpfiles.conf"
CONFIG = ROOT / "config" / "implementd.toml"

SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(SYSTEMD_ANALYZE is None, reason="systemd-analyze not installed")

Entries = list[tuple[str, str, str, int]]


def parse_unit(text: str) -> Entries:
    """(section, key, value, line) for every assignment, in order, duplicates kept.

    systemd syntax: ``#``/``;`` comments, ``[Section]`` headers, ``Key=Value`` with whitespace
    around ``=`` ignored, a trailing backslash continuing the line. Anything else is an error.
    """
    entries: Entries = []
    section = ""
    pending = ""
    start = 0
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if pending:
            line = pending + " " + line
        elif not line or line[0] in "#;":
            continue
        else:
            start = number
        if line.endswith("\\"):
            pending = line[:-1].rstrip()
            continue
        pending = ""
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, sep, value = line.partition("=")
        assert sep, f"line {number}: not an assignment: {raw!r}"
        assert section, f"line {number}: assignment outside a section"
        entries.append((section, key.strip(), value.strip(), start))
    assert not pending, "file ends in a line continuation"
    return entries


def values(entries: Entries, section: str, key: str) -> list[str]:
    return [v for s, k, v, _ in entries if s == section and k == key]


def single(entries: Entries, section: str, key: str) -> str:
    found = values(entries, section, key)
    assert len(found) == 1, f"[{section}] {key}= set {len(found)} times: {found}"
    return found[0]


def words(entries: Entries, section: str, key: str) -> list[str]:
    return [w for v in values(entries, section, key) for w in v.split()]


_UNITS_S = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "sec": 1.0, "min": 60.0, "": 1.0}


def timespan(text: str) -> float:
    """systemd.time(7) span, the subset used here ("2s", "100ms", "5", "1min 30s")."""
    total = 0.0
    parts = re.findall(r"(\d+(?:\.\d+)?)\s*([a-z]*)", text)
    assert parts, text
    for number, unit in parts:
        assert unit in _UNITS_S, f"unit {unit!r} in {text!r}"
        total += float(number) * _UNITS_S[unit]
    return total


def si_rate(text: str) -> int:
    match = re.fullmatch(r"(\d+)([KM]?)", text)
    assert match, text
    return int(match[1]) * {"": 1, "K": 1000, "M": 1_000_000}[match[2]]


@pytest.fixture(scope="module")
def service() -> Entries:
    return parse_unit(SERVICE.read_text())


@pytest.fixture(scope="module")
def oneshot() -> Entries:
    return parse_unit(ONESHOT.read_text())


@pytest.fixture(scope="module")
def network() -> Entries:
    return parse_unit(NETWORK.read_text())


@pytest.fixture(scope="module")
def config_can() -> tuple[str, int]:
    config = load_config(CONFIG)
    return config.can.channel, config.can.bitrate


# -- the parser itself ----------------------------------------------------------------------


def test_parser_keeps_duplicates_and_continuations() -> None:
    entries = parse_unit(
        "# c\n[Unit]\nAfter=a.service\n; c\nAfter = b.service\n[Service]\n"
        "ExecStart=/bin/x \\\n  --flag\n"
    )
    assert entries == [
        ("Unit", "After", "a.service", 3),
        ("Unit", "After", "b.service", 5),
        ("Service", "ExecStart", "/bin/x --flag", 7),
    ]
    with pytest.raises(AssertionError):
        parse_unit("[Unit]\nnot a directive\n")


# -- implementd.service ---------------------------------------------------------------------


def test_service_notify_watchdog_restart(service: Entries) -> None:
    assert single(service, "Service", "Type") == "notify"
    assert single(service, "Service", "NotifyAccess") == "main"
    watchdog = timespan(single(service, "Service", "WatchdogSec"))
    assert watchdog == pytest.approx(2.0)
    # The daemon pings from its control loop at half the timeout: many ticks per ping even at
    # the slowest allowed control rate (10 Hz), so ping pacing, not the tick, decides.
    assert watchdog / 2 >= 5 * (1 / 10.0)
    assert single(service, "Service", "Restart") == "on-failure"
    assert timespan(single(service, "Service", "RestartSec")) >= 1.0
    assert single(service, "Unit", "StartLimitIntervalSec") == "0"
    assert single(service, "Service", "KillSignal") == "SIGTERM"
    # systemctl reload: SIGHUP, which the daemon turns into a reload (presets, [logging]),
    # never a stop (tests/test_reliability_signals.py)
    assert single(service, "Service", "ExecReload") == "kill -HUP $MAINPID"
    assert timespan(single(service, "Service", "TimeoutStopSec")) == pytest.approx(5.0)
    assert timespan(single(service, "Service", "TimeoutStartSec")) >= 10.0
    assert "PYTHONFAULTHANDLER=1" in words(service, "Service", "Environment")


def test_service_exec_start(service: Entries) -> None:
    assert single(service, "Service", "ExecStart").split() == [
        "/usr/bin/implementd",
        "run",
        "--config",
        "/etc/implementd/implementd.toml",
    ]


def test_restart_prevent_exit_status_is_the_cli_error_code(
    service: Entries, tmp_path: Path
) -> None:
    # A bad configuration must exit with exactly the status the unit refuses to restart on.
    bad = tmp_path / "bad.toml"
    bad.write_text("[gnss]\nno_such_key = 1\n")
    result = subprocess.run(
        [sys.executable, "-m", "implementd.cli", "run", "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert "no_such_key" in result.stderr
    assert words(service, "Service", "RestartPreventExitStatus") == [str(result.returncode)]


def test_service_identity_and_directories(service: Entries) -> None:
    assert single(service, "Service", "User") == "implementd"
    assert single(service, "Service", "Group") == "implementd"
    assert words(service, "Service", "SupplementaryGroups") == ["dialout"]
    assert single(service, "Service", "StateDirectory") == "implementd"
    assert single(service, "Service", "StateDirectoryMode") == "0750"
    assert single(service, "Service", "RuntimeDirectory") == "implementd"
    assert single(service, "Service", "RuntimeDirectoryMode") == "0750"
    assert single(service, "Service", "UMask") == "0027"
    assert single(service, "Install", "WantedBy") == "multi-user.target"


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("ProtectSystem", "strict"),
        ("ProtectHome", "yes"),
        ("NoNewPrivileges", "yes"),
        ("PrivateTmp", "yes"),
        ("ProtectKernelTunables", "yes"),
        ("ProtectKernelModules", "yes"),
        ("ProtectKernelLogs", "yes"),
        ("ProtectControlGroups", "yes"),
        ("ProtectClock", "yes"),
        ("ProtectHostname", "yes"),
        ("RestrictNamespaces", "yes"),
        ("RestrictRealtime", "yes"),
        ("RestrictSUIDSGID", "yes"),
        ("LockPersonality", "yes"),
        ("SystemCallArchitectures", "native"),
        ("DevicePolicy", "closed"),
        ("CapabilityBoundingSet", ""),
        ("AmbientCapabilities", ""),
    ],
)
def test_service_hardening(service: Entries, key: str, value: str) -> None:
    assert single(service, "Service", key) == value


def test_service_network_and_devices(service: Entries) -> None:
    assert sorted(words(service, "Service", "RestrictAddressFamilies")) == ["AF_CAN", "AF_UNIX"]
    # Would hide /dev/ttyUSB0 (PrivateDevices) or can0 (PrivateNetwork).
    for key in ("PrivateDevices", "PrivateNetwork", "DynamicUser"):
        assert values(service, "Service", key) == []
    allow = [tuple(v.split()) for v in values(service, "Service", "DeviceAllow")]
    assert ("char-ttyUSB", "rw") in allow
    assert ("char-ttyACM", "rw") in allow
    # Major 4 is shared with the virtual consoles; pts only in a test drop-in.
    assert all(spec not in ("char-ttyS", "char-tty", "char-pts") for spec, *_ in allow)
    # The device groups resolve at start only if their drivers are loaded: modprobe@ first.
    for module in ("usbserial", "cdc_acm"):
        unit = f"modprobe@{module}.service"
        assert unit in words(service, "Unit", "Wants")
        assert unit in words(service, "Unit", "After")


def test_service_waits_for_the_configured_can_channel(
    service: Entries, config_can: tuple[str, int]
) -> None:
    channel, _ = config_can
    device = f"sys-subsystem-net-devices-{channel}.device"
    assert device in words(service, "Unit", "Wants")
    assert device in words(service, "Unit", "After")
    assert values(service, "Unit", "BindsTo") == []  # a replug must not stop the daemon
    assert {"implementd-can0.service", "systemd-networkd.service"} <= set(
        words(service, "Unit", "After")
    )
    assert "network-online.target" not in words(service, "Unit", "After") + words(
        service, "Unit", "Wants"
    )


def test_every_directive_block_is_commented() -> None:
    # "Comment every directive's why": each run of consecutive directives under a comment.
    lines = SERVICE.read_text().splitlines()
    for index, line in enumerate(lines):
        text = line.strip()
        if not text or text[0] in "#;[":
            continue
        above = index - 1
        while above >= 0 and lines[above].strip() and lines[above].strip()[0] not in "#;[":
            above -= 1
        assert above >= 0, f"line {index + 1}: {text}"
        assert lines[above].strip().startswith("#"), f"uncommented: line {index + 1}: {text}"
        # A run of at most 3 directives may share one comment.
        assert index - above <= 3, f"line {index + 1}: {text}: comment it"


# -- CAN link set-ups -------------------------------------------------------------------------

# systemd.network(5), systemd 252: the keys this file may use, by section.
_NETWORK_KEYS = {
    "Match": {"Name", "Type", "MACAddress", "Driver", "Path", "Kind", "Property"},
    "Link": {"RequiredForOnline", "ActivationPolicy", "MTUBytes", "RequiredFamilyForOnline"},
    "CAN": {
        "BitRate",
        "SamplePoint",
        "TimeQuantaNSec",
        "PropagationSegment",
        "PhaseBufferSegment1",
        "PhaseBufferSegment2",
        "SyncJumpWidth",
        "DataBitRate",
        "DataSamplePoint",
        "FDMode",
        "FDNonISO",
        "RestartSec",
        "Termination",
        "TripleSampling",
        "BusErrorReporting",
        "ListenOnly",
        "Loopback",
        "OneShot",
        "PresumeAck",
        "ClassicDataLengthCode",
    },
}


def test_network_file(network: Entries, config_can: tuple[str, int]) -> None:
    channel, bitrate = config_can
    for section, key, _, line in network:
        assert section in _NETWORK_KEYS, f"line {line}: unknown section [{section}]"
        assert key in _NETWORK_KEYS[section], f"line {line}: unknown key [{section}] {key}="
    assert single(network, "Match", "Name") == channel
    assert single(network, "Match", "Type") == "can"
    assert si_rate(single(network, "CAN", "BitRate")) == bitrate
    assert timespan(single(network, "CAN", "RestartSec")) == pytest.approx(0.1)
    assert single(network, "Link", "RequiredForOnline") == "no"


def test_network_keys_exist_in_installed_manual(network: Entries) -> None:
    # The local systemd's own documentation, when installed, must know every key used.
    man = shutil.which("man")
    if man is None:
        pytest.skip("man not installed")
    page = subprocess.run(
        [man, "-P", "cat", "systemd.network"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        env={"MANWIDTH": "200", "PATH": "/usr/bin:/bin", "LANG": "C.UTF-8"},
    )
    if page.returncode != 0 or "[CAN] SECTION OPTIONS" not in page.stdout:
        pytest.skip("systemd.network(5) not installed")
    documented = set(re.findall(r"^\s+([A-Z][A-Za-z0-9]+)=", page.stdout, re.MULTILINE))
    documented |= {
        k
        for group in re.findall(r"^\s+((?:[A-Z]\w+=, )+[A-Z]\w+=)", page.stdout, re.MULTILINE)
        for k in re.findall(r"(\w+)=", group)
    }
    for _, key, _, line in network:
        assert key in documented, f"line {line}: {key}= not in systemd.network(5)"


def test_oneshot_alternative(oneshot: Entries, config_can: tuple[str, int]) -> None:
    channel, bitrate = config_can
    device = f"sys-subsystem-net-devices-{channel}.device"
    assert single(oneshot, "Service", "Type") == "oneshot"
    assert single(oneshot, "Service", "RemainAfterExit") == "yes"
    assert single(oneshot, "Unit", "BindsTo") == device
    assert device in words(oneshot, "Unit", "After")
    assert "implementd.service" in words(oneshot, "Unit", "Before")
    assert single(oneshot, "Install", "WantedBy") == device
    commands = [v.split() for v in values(oneshot, "Service", "ExecStart")]
    assert commands == [
        ["ip", "link", "set", channel, "type", "can", "bitrate", str(bitrate), "restart-ms", "100"],
        ["ip", "link", "set", channel, "up"],
    ]
    assert single(oneshot, "Service", "ExecStartPre").split() == [
        "-ip",
        "link",
        "set",
        channel,
        "down",
    ]
    assert words(oneshot, "Service", "CapabilityBoundingSet") == ["CAP_NET_ADMIN"]


# -- systemd's own parsers ----------------------------------------------------------------------


def _verify(unit: Path, tmp_path: Path) -> list[str]:
    """Diagnostics ``systemd-analyze verify`` prints about ``unit`` (run on a temp copy).

    The copy's ExecStart binary is replaced by an existing executable: verify checks that the
    command exists, and /usr/bin/implementd is not installed here. Lines about other units
    (the host's own) are not ours to judge.
    """
    assert SYSTEMD_ANALYZE is not None
    text = unit.read_text()
    implementd = Path(sys.executable).with_name("implementd")
    stand_in = str(implementd) if implementd.exists() else "/bin/true"
    text = text.replace("ExecStart=/usr/bin/implementd", f"ExecStart={stand_in}")
    copy = tmp_path / unit.name
    copy.write_text(text)
    result = subprocess.run(
        [SYSTEMD_ANALYZE, "verify", "--man=no", "--generators=no", str(copy)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    output = (result.stdout + result.stderr).splitlines()
    ours = [line for line in output if unit.name in line]
    if result.returncode != 0:
        ours.append(f"exit status {result.returncode}: {output}")
    return ours


@needs_analyze
def test_systemd_analyze_verify_service(tmp_path: Path) -> None:
    assert _verify(SERVICE, tmp_path) == []


@needs_analyze
def test_systemd_analyze_verify_oneshot(tmp_path: Path) -> None:
    if shutil.which("ip") is None:
        pytest.skip("iproute2 (ip) not installed: verify would report the missing command")
    assert _verify(ONESHOT, tmp_path) == []


@needs_analyze
@pytest.mark.parametrize(
    ("good", "bad"),
    [
        ("ProtectSystem=strict", "ProtectSytem=strict"),  # typo'd key
        ("Type=notify", "Type=notfy"),  # bad value
        ("[Service]", "[Servce]"),  # typo'd section
        ("RestrictAddressFamilies=AF_UNIX AF_CAN", "RestrictAddressFamilies=AF_UNIX AF_CAM"),
    ],
)
def test_systemd_analyze_verify_catches_typos(tmp_path: Path, good: str, bad: str) -> None:
    # The verify check above must be able to fail: the same unit with one typo is reported.
    broken = tmp_path / "src" / SERVICE.name
    broken.parent.mkdir()
    text = SERVICE.read_text()
    assert good in text
    broken.write_text(text.replace(good, bad, 1))
    diagnostics = _verify(broken, tmp_path)
    assert diagnostics, f"{bad!r} was not reported"


@needs_analyze
def test_systemd_analyze_security_exposure(tmp_path: Path) -> None:
    assert SYSTEMD_ANALYZE is not None
    copy = tmp_path / SERVICE.name
    copy.write_text(SERVICE.read_text())
    result = subprocess.run(
        [SYSTEMD_ANALYZE, "security", "--offline=yes", "--no-pager", str(copy)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", result.stdout)
    if match is None:
        pytest.skip(f"this systemd-analyze has no offline security: {result.stderr.strip()}")
    # 1.3 when written (10 = unprotected). A broad guard: dropping the capability, system
    # call or address-family restrictions pushes it past 1.5; each directive is asserted above.
    assert float(match[1]) <= 1.5


# -- sysusers.d and tmpfiles.d ------------------------------------------------------------------


def _run(tool: str, root: Path, conf: Path, *args: str) -> subprocess.CompletedProcess[str]:
    binary = shutil.which(tool)
    if binary is None:
        pytest.skip(f"{tool} not installed")
    return subprocess.run(
        [binary, f"--root={root}", *args, "-"],
        input=conf.read_text(),
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def _table(path: Path) -> dict[str, list[str]]:
    return {line.split(":")[0]: line.split(":") for line in path.read_text().splitlines()}


def test_sysusers_and_tmpfiles_in_a_scratch_root(tmp_path: Path) -> None:
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    # The distribution's base groups first, as on a real system (dialout is GID 20 on Debian).
    basic = Path("/usr/lib/sysusers.d/basic.conf")
    if basic.exists() and shutil.which("systemd-sysusers"):
        first = _run("systemd-sysusers", root, basic)
        assert first.returncode == 0, first.stderr
    result = _run("systemd-sysusers", root, SYSUSERS)
    assert result.returncode == 0, result.stderr
    passwd = _table(root / "etc" / "passwd")
    group = _table(root / "etc" / "group")
    user = passwd["implementd"]
    assert int(user[2]) < 1000  # a system user
    assert user[5] == "/var/lib/implementd"
    assert user[6].endswith("nologin")
    assert group["implementd"][2] == user[3]  # its own primary group
    assert "implementd" in group["dialout"][3].split(",")
    if basic.exists() and "dialout" in basic.read_text():
        assert group["dialout"][2] == "20"  # reused, not created anew

    result = _run("systemd-tmpfiles", root, TMPFILES, "--create")
    assert result.returncode == 0, result.stderr
    etc = (root / "etc" / "implementd").stat()
    state = (root / "var" / "lib" / "implementd").stat()
    assert (etc.st_uid, etc.st_gid, etc.st_mode & 0o7777) == (0, int(user[3]), 0o750)
    assert (state.st_uid, state.st_gid, state.st_mode & 0o7777) == (
        int(user[2]),
        int(user[3]),
        0o750,
    )
    # /run/implementd belongs to RuntimeDirectory=, not to tmpfiles.
    assert not (root / "run" / "implementd").exists()
