"""``implementd gnss decode FILE...``: run NMEA/UBX captures through the daemon's own decoder.

Each file is read as bytes (one physical line, at most 64 kB, per ``feed`` call) through a
fresh receiver for ``--protocol`` (:func:`implementd.protocol.gnss.make_receiver`; default
"auto": NMEA and UBX on one stream, as ``gnss.protocol``), exactly as the serial port would
feed it, and every accepted event is printed as one JSON object per line:

* ``{"type": "fix", ...}`` for a GGA or a UBX NAV-PVT/NAV-HPPOSLLH: ``source``, ``talker``
  ("" for UBX), ``utc`` (seconds of the UTC day or null),
  ``lat``/``lon`` (degrees), ``alt`` (m above MSL), ``geoid_sep``, ``height`` (ellipsoidal),
  ``quality`` and ``quality_name``, ``sats``, ``hdop``, ``age`` (s), ``station``;
* ``{"type": "heading", ...}``: ``talker``, ``source`` (HDT/THS/AVR/HRP/RELPOSNED),
  ``heading_deg``, ``yaw`` (rad, CCW from east), ``mode``, ``roll``/``pitch`` (rad or null);
* ``{"type": "speed", ...}``: ``source`` (VTG/RMC/NAV-PVT), ``talker``, ``speed_mps``,
  ``course_deg``, ``mode``, ``nav_status``;

each with ``file``, ``line`` (1-based physical line on which the sentence ended) and
``offset``. A capture has no receipt times, so ``received_at`` is the byte offset just past
the line that completed the sentence (a monotonic counter, not seconds); it is printed as
``offset``. After each file comes ``{"type": "summary", ...}`` with the receiver's counters:
accepted per sentence type, rejected per reason (all reasons, zeros included), ignored per
sentence type, ``bytes_discarded``, plus ``comments``, ``bytes`` and ``nul_after_dollar``
(lines that were ``$`` then NUL; when nothing else decoded, the file is taken for UTF-16 text
and a hint goes to stderr); with UBX decoding also ``ubx`` (``frames``, and
accepted/rejected/ignored per message, ``bytes_discarded``) and
``superseded`` (NMEA events dropped because UBX delivered that kind, see
:mod:`implementd.protocol.gnss`).

Lines that start with ``#`` and are text (UTF-8 without control characters) are the gpsd test
logs' header comments and are skipped, counted as ``comments``; a ``#`` that begins a run of
binary (a UBX frame can start with that byte) is data and goes to the receiver. A comment may
quote a sentence (``#  $GPGSV,3,3,...*72``), which is why they are not merely fed through.

Exit status: 0 when every file was read, 2 when one was missing or unreadable (named on
stderr; the other files are still decoded). When stdout's reader goes away (``| head``) the
command ends quietly (the entry point's BrokenPipe handling), not with "cannot read".
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any, TextIO

from implementd.errors import ImplementdError
from implementd.protocol.gnss import GnssProtocol, GnssReceiver, make_receiver
from implementd.protocol.nmea import (
    DEFAULT_MAX_LINE_LENGTH,
    GgaFix,
    HeadingReading,
    NmeaEvent,
    RejectReason,
    SpeedReading,
)

__all__ = [
    "EXIT_OK",
    "EXIT_UNREADABLE",
    "add_arguments",
    "add_decode_arguments",
    "decode",
    "event_record",
    "run",
]

EXIT_OK = 0
EXIT_UNREADABLE = 2
_CHUNK = 65536


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``implementd gnss``'s tools: ``decode`` (:func:`add_decode_arguments`)."""
    tools = parser.add_subparsers(dest="gnss_command", required=True)
    add_decode_arguments(
        tools.add_parser(
            "decode", help="decode NMEA/UBX logs: one JSON line per fix, heading or speed"
        )
    )


def add_decode_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``gnss decode``: ``args.files``, ``args.max_line_length``, ``args.protocol``
    (:func:`run` passes them to :func:`decode`)."""
    parser.add_argument("files", nargs="+", metavar="FILE", help="NMEA capture(s) to decode")
    parser.add_argument(
        "--max-line-length",
        type=int,
        default=DEFAULT_MAX_LINE_LENGTH,
        metavar="N",
        help=f"longest accepted line in characters (default {DEFAULT_MAX_LINE_LENGTH})",
    )
    parser.add_argument(
        "--protocol",
        choices=[p.value for p in GnssProtocol],
        default=GnssProtocol.AUTO.value,
        help="what the stream carries, as gnss.protocol (default auto: NMEA and UBX)",
    )


def _is_text(chunk: bytes) -> bool:
    try:
        text = chunk.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return all(ch >= " " or ch in "\t\r\n" for ch in text) and "\x7f" not in text


def event_record(event: NmeaEvent) -> dict[str, Any]:
    """The JSON fields of one event (without file/line/offset)."""
    if isinstance(event, GgaFix):
        return {
            "type": "fix",
            "source": event.source,
            "talker": event.talker,
            "utc": event.utc_seconds,
            "lat": event.latitude_deg,
            "lon": event.longitude_deg,
            "alt": event.altitude_m,
            "geoid_sep": event.geoid_separation_m,
            "height": event.height_m,
            "quality": int(event.quality),
            "quality_name": event.quality.name,
            "sats": event.satellites,
            "hdop": event.hdop,
            "age": event.correction_age_s,
            "station": event.station_id,
        }
    if isinstance(event, HeadingReading):
        return {
            "type": "heading",
            "talker": event.talker,
            "source": event.source,
            "heading_deg": event.heading_deg,
            "yaw": event.yaw,
            "mode": event.mode,
            "roll": event.roll,
            "pitch": event.pitch,
        }
    assert isinstance(event, SpeedReading)
    return {
        "type": "speed",
        "source": event.source,
        "talker": event.talker,
        "speed_mps": event.speed_mps,
        "course_deg": event.course_deg,
        "mode": event.mode,
        "nav_status": event.nav_status,
    }


def _counters_under(counters: Mapping[str, int], group: str) -> dict[str, int]:
    """The receiver's ``<group>.<name>`` counters by name, in the receiver's order."""
    prefix = f"{group}."
    return {k.removeprefix(prefix): v for k, v in counters.items() if k.startswith(prefix)}


def _write(out: TextIO, record: dict[str, Any]) -> None:
    out.write(json.dumps(record, separators=(",", ":")) + "\n")


def _decode_file(
    name: str, path: str | os.PathLike[str], out: TextIO, max_line: int, protocol: GnssProtocol
) -> tuple[int, str]:
    """Decode one file to ``out``; returns its count of lines that looked like UTF-16 or
    UTF-32 text, and which of the two (from the first line with a '$': then three NULs is
    UTF-32)."""
    receiver = make_receiver(protocol, max_line_length=max_line)
    offset = 0
    line_no = 1
    comments = 0
    at_line_start = True
    in_comment = False

    def emit(events: list[NmeaEvent]) -> None:
        for event in events:
            record: dict[str, Any] = {"file": name, "line": line_no, "offset": offset}
            record.update(event_record(event))
            _write(out, record)

    first = b""
    with open(path, "rb") as fh:
        while chunk := fh.readline(_CHUNK):
            first = first or (chunk if b"$" in chunk else b"")  # the first sentence's line
            offset += len(chunk)
            if at_line_start and chunk[:1] == b"#" and _is_text(chunk):
                comments += 1
                in_comment = True
            elif not (in_comment and _is_text(chunk)):
                in_comment = False
                emit(receiver.feed(chunk, float(offset)))
            at_line_start = chunk.endswith(b"\n")
            if at_line_start:
                in_comment = False
                line_no += 1
    line_no -= 1 if at_line_start else 0
    emit(receiver.flush(float(offset)))
    stats = receiver.stats
    summary: dict[str, Any] = {
        "file": name,
        "type": "summary",
        "bytes": offset,
        "comments": comments,
        "lines": stats.get("lines", 0),
        "accepted": _counters_under(stats, "accepted"),
        "rejected": {r.value: stats.get(f"rejected.{r.value}", 0) for r in RejectReason},
        "ignored": _counters_under(stats, "ignored"),
        "bytes_discarded": stats["bytes_discarded"],
        "nul_after_dollar": stats.get("nul_after_dollar", 0),
    }
    if isinstance(receiver, GnssReceiver):
        ubx = _counters_under(stats, "ubx")
        summary["ubx"] = {
            "frames": ubx["frames"],
            "accepted": _counters_under(ubx, "accepted"),
            "rejected": _counters_under(ubx, "rejected"),
            "ignored": _counters_under(ubx, "ignored"),
            "bytes_discarded": ubx["bytes_discarded"],
        }
        summary["superseded"] = _counters_under(stats, "superseded")
    _write(out, summary)
    # UTF-16 text: every '$' is followed by a NUL and nothing decodes (binary between
    # sentences, as in a u-blox log, has some such lines beside decoded ones)
    decoded = sum(summary["accepted"].values()) + sum(summary["ignored"].values())
    decoded += sum(summary.get("ubx", {}).get("accepted", {}).values())
    wide = int(summary["nul_after_dollar"]) if decoded == 0 else 0
    return wide, "UTF-32" if b"$\x00\x00\x00" in first else "UTF-16"


def run(args: argparse.Namespace) -> int:
    """``implementd gnss decode``: the named files to stdout."""
    return decode(
        args.files, sys.stdout, max_line_length=args.max_line_length, protocol=args.protocol
    )


def decode(
    files: Sequence[str | os.PathLike[str]],
    out: TextIO,
    *,
    max_line_length: int = DEFAULT_MAX_LINE_LENGTH,
    protocol: GnssProtocol | str = GnssProtocol.AUTO,
    err: TextIO | None = None,
) -> int:
    """Decode each file to ``out`` as JSON lines; 0 if all were read, 2 if one was not."""
    err = sys.stderr if err is None else err
    try:
        chosen = GnssProtocol(protocol)
        make_receiver(chosen, max_line_length=max_line_length)
    except (ImplementdError, ValueError) as exc:
        err.write(f"implementd gnss decode: {exc}\n")
        return EXIT_UNREADABLE
    status = EXIT_OK
    for path in files:
        name = os.fspath(path)
        try:
            wide, encoding = _decode_file(name, path, out, max_line_length, chosen)
        except BrokenPipeError:
            raise  # stdout's reader went away (| head): the entry point ends quietly
        except OSError as exc:
            reason = exc.strerror or type(exc).__name__
            err.write(f"implementd gnss decode: cannot read {name!r}: {reason}\n")
            status = EXIT_UNREADABLE
            continue
        if wide:
            err.write(
                f"implementd gnss decode: {name}: nothing decoded and {wide} line(s) rejected "
                f"MALFORMED with a NUL after '$': it looks like {encoding} text, but NMEA is "
                f"ASCII; convert it, e.g. iconv -f {encoding} -t ASCII\n"
            )
    return status
