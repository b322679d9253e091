"""Regenerate the broken DBC fixtures from dbc/implementd.dbc (run after editing the DBC).

python tests/data/dbc/make_fixtures.py
"""

from __future__ import annotations

import re
from pathlib import Path

HERE = Path(__file__).resolve().parent
SOURCE = HERE.parents[2] / "dbc" / "implementd.dbc"


def sub(text: str, old: str, new: str) -> str:
    if old not in text:
        raise SystemExit(f"fixture recipe out of date: {old!r} not in {SOURCE}")
    return text.replace(old, new, 1)


def main() -> None:
    src = SOURCE.read_text()
    fx: dict[str, tuple[str, str]] = {}

    t = sub(src, ' SG_ STEER_ENABLE : 16|1@1+ (1,0) [0|1] "" VEHICLE_ECU\n', "")
    t = re.sub(r'CM_ SG_ 256 STEER_ENABLE "[^"]*";\n', "", t)
    fx["missing_signal.dbc"] = (t, "STEER_CMD lacks STEER_ENABLE")

    t = re.sub(r"BO_ 272 STEER_ANGLE_SENSOR:.*?\n\n", "", src, flags=re.S)
    t = re.sub(r"CM_ (BO_|SG_) 272 [^;]*;\n", "", t)
    t = re.sub(r'BA_ "GenMsgCycleTime" BO_ 272 \d+;\n', "", t)
    fx["missing_message.dbc"] = (t, "no STEER_ANGLE_SENSOR message")

    t = sub(src, "WHEEL_ANGLE : 0|16@1- (0.005,0)", "WHEEL_ANGLE : 0|16@1- (0.1,0)")
    fx["coarse_angle.dbc"] = (t, "WHEEL_ANGLE factor 0.1 deg, coarser than 0.01 deg")

    t = sub(src, "SPEED : 0|16@1- (0.001,0)", "SPEED : 7|16@0- (0.001,0)")
    fx["big_endian.dbc"] = (t, "SPEED is big-endian (Motorola)")

    t = sub(src, "SPEED_VALID : 16|1@1+", "SPEED_VALID : 15|1@1+")
    fx["overlapping.dbc"] = (t, "SPEED_VALID overlaps SPEED")

    t = sub(src, '3 "FAULT" ;', '3 "FAILSAFE" ;')
    fx["enum_mismatch.dbc"] = (t, "CTRL_MODE value 3 named FAILSAFE")

    t = src.replace("BO_ 256 STEER_CMD", "BO_ 2147483904 STEER_CMD").replace(
        " 256 ", " 2147483904 "
    )
    fx["extended_id.dbc"] = (t, "STEER_CMD has extended ID 0x100")

    t = sub(src, "IMPL_TS : 32|14@1- (1,0) [-5000|5000]", "IMPL_TS : 32|14@1- (1,0) [-9000|9000]")
    t = sub(
        t,
        ' SG_ COUNTER : 48|4@1+ (1,0) [0|15] "" VEHICLE_ECU\n'
        ' SG_ CHECKSUM : 56|8@1+ (1,0) [0|255] "" VEHICLE_ECU\n\nBO_ 272',
        ' SG_ COUNTER : 48|3@1+ (1,0) [0|7] "" VEHICLE_ECU\n'
        ' SG_ CHECKSUM : 56|8@1+ (1,0) [0|255] "" VEHICLE_ECU\n\nBO_ 272',
    )
    fx["two_problems.dbc"] = (t, "IMPL_TS range beyond 14 bits; STEER_CMD COUNTER 3 bits")

    for name, (text, what) in fx.items():
        marked = sub(text, 'CM_ "implementd', f'CM_ "BROKEN TEST FIXTURE ({what}). implementd')
        (HERE / name).write_text(marked)
    (HERE / "not_a_dbc.dbc").write_bytes(b"\x00\x01\x02 this is not a DBC file \xff\xfe\n")


if __name__ == "__main__":
    main()
