"""The live vehicle simulator at rates an emulated guest keeps up with (for test_vcan_daemon).

``implementd sim SCENARIO --live`` runs :class:`implementd.sim.live.LiveVehicle` at its default
rates: physics and steering encoder at 100 Hz, speed 50 Hz, ECU status 20 Hz, and an ECU that
drops a set-point older than 0.1 s. Under QEMU software emulation (scripts/vcan-suite) that
saturates the guest: the simulator stalls for whole seconds and the daemon misses its ticks.
This runs the same simulator, in its own process, the way the CLI does (same logging, same
report line), with those rates given on the command line. ``implementd sim --live`` has no
options for them (yet).

Cutting one wire (test_injected_frames_are_counted_by_reason_and_ignored): SIGUSR1 stops the
VEHICLE_SPEED frames (``LiveVehicle.set_silent``: none made, its counter not advanced) and sends
one extended frame :data:`CUT_MARKER_ID` after the last of them, so that a capture holds every
speed frame sent before the cut once it holds the marker; SIGUSR2 restores them (the next one
carries the next counter). Everything else (GNSS, encoder, ECU) goes on meanwhile: freezing the
whole process (SIGSTOP) also stopped the GNSS epochs, and the daemon lets go without a pose
(its dead reckoning ends 0.5 s after the last epoch) whatever its staleness thresholds say.

Usage: python tests/vcan/live_sim.py SCENARIO --serial-link PATH --can-channel vcan0
       [--speed M/S] [--physics-rate HZ] [--encoder-rate HZ] [--speed-rate HZ] [--ecu-rate HZ]
       [--setpoint-timeout S] [--protocol dbc|isobus]
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

import can

# extended (the daemon's kernel filters drop it), "CUT" in its data; test_vcan_daemon waits for it
CUT_MARKER_ID = 0x1FFFFFFD
CUT_MARKER_DATA = b"CUT"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario")
    parser.add_argument("--serial-link", required=True, type=Path)
    parser.add_argument("--can-interface", default="socketcan")
    parser.add_argument("--can-channel", default="vcan0")
    parser.add_argument("--speed", type=float)
    parser.add_argument("--physics-rate", type=float, default=100.0)
    parser.add_argument("--encoder-rate", type=float, default=100.0)
    parser.add_argument("--speed-rate", type=float, default=50.0)
    parser.add_argument("--ecu-rate", type=float, default=20.0)
    parser.add_argument("--setpoint-timeout", type=float, default=0.1)
    parser.add_argument("--protocol", choices=("dbc", "isobus"), default="dbc")
    args = parser.parse_args(argv)

    from implementd.logs import configure_logging
    from implementd.protocol.can import MessageKind
    from implementd.sim.live import LiveReport, LiveSettings, LiveVehicle
    from implementd.sim.scenario import load_scenario

    configure_logging(level="info")
    scenario = load_scenario(args.scenario)
    vehicle = LiveVehicle(
        scenario,
        scenario.runs[0],
        LiveSettings(
            serial_link=args.serial_link,
            can_interface=args.can_interface,
            can_channel=args.can_channel,
            speed=args.speed,
            physics_rate=args.physics_rate,
            encoder_rate=args.encoder_rate,
            speed_rate=args.speed_rate,
            ecu_rate=args.ecu_rate,
            setpoint_timeout=args.setpoint_timeout,
            protocol=args.protocol,
        ),
    )

    def cut_speed(cut: bool) -> None:
        vehicle.set_silent(MessageKind.VEHICLE_SPEED, cut)
        if cut:  # sent at the next tick, before that tick's (now absent) speed frame
            marker = can.Message(
                arbitration_id=CUT_MARKER_ID, is_extended_id=True, data=CUT_MARKER_DATA
            )
            vehicle.inject_can(marker)

    async def run() -> LiveReport:
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGUSR1, cut_speed, True)
        loop.add_signal_handler(signal.SIGUSR2, cut_speed, False)
        return await vehicle.run()

    report = asyncio.run(run())
    print(
        f"stop: {report.stop_reason}; {report.duration:.1f} s; set-points enabled "
        f"{report.setpoints_enabled}, disabled {report.setpoints_disabled}, "
        f"rejected {report.setpoints_rejected}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
