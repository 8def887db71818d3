"""The XY-table firmware (its own C++ logic compiled for the host), the emulator and the XYTable driver."""

import shutil
import subprocess
import time

import pytest

from motionparallax.sources.rig import RigEmulator, RigError, XYTable, build_host_firmware

pytestmark = pytest.mark.skipif(shutil.which("g++") is None, reason="the emulator compiles the firmware with g++")


def firmware(lines: list[str], *args: str) -> list[str]:
    """Feed command lines to the host build of the firmware; return its reply lines."""
    out = subprocess.run(
        [str(build_host_firmware()), *args],
        input="".join(line + "\n" for line in lines),
        capture_output=True,
        text=True,
        timeout=30,
    )
    return out.stdout.splitlines()


def test_firmware_parser_accepts_the_protocol_and_rejects_malformed_input():
    replies = firmware(
        [
            "ID?",
            "POS?",
            "MOVE 10",
            "HOME",
            "MOVE 30",
            "  POS?  ",
            "MOVE 12.5",
            "POS?",
            "CFG?",
            "MOVE -1",
            "MOVE 300.5",
            "MOVE abc",
            "MOVE",
            "MOVE 10 20",
            "MOVE nan",
            "home",
            "FOO",
            "",
            "POS? x",
            "A" * 80,
            "STOP",
        ]
    )
    assert replies == [
        "OK ID motionparallax-xytable 1",
        "OK POS 0.000",
        "ERR 4 not homed: send HOME first",
        "OK HOME 0.000",
        "OK MOVE 30.000",
        "OK POS 30.000",
        "OK MOVE 12.500",
        "OK POS 12.500",
        "OK CFG steps_per_mm=80.000 travel_mm=300.000 speed_mm_s=20.000",
        "ERR 3 position must be in [0, 300.000] mm",
        "ERR 3 position must be in [0, 300.000] mm",
        "ERR 2 bad number",
        "ERR 2 MOVE needs a position in mm",
        "ERR 2 bad number",
        "ERR 2 bad number",
        "ERR 1 unknown command",
        "ERR 1 unknown command",
        "ERR 1 unknown command",
        "ERR 1 unknown command",
        "ERR 5 line too long",
        "OK STOP 12.500",
    ]


def test_firmware_stops_at_an_obstacle_and_needs_homing_again():
    assert firmware(["HOME", "MOVE 100", "POS?", "MOVE 5"], "37.5", "80", "300", "20", "0", "50") == [
        "OK HOME 0.000",
        "ERR 6 limit switch hit at 49.500 mm: HOME again",
        "OK POS 49.500",
        "ERR 4 not homed: send HOME first",
    ]


def test_driver_moves_the_table():
    with RigEmulator(start_mm=12.0) as emu, XYTable(emu.url, timeout=1.0) as table:
        assert (table.steps_per_mm, table.travel_mm, table.speed_mm_s) == (80.0, 300.0, 20.0)
        assert table.home() == 0.0
        for k in range(5):  # a sweep: 4 steps of 3 cm
            assert table.move(30.0 * k) == pytest.approx(30.0 * k)
        assert table.position() == pytest.approx(120.0)
        with pytest.raises(RigError, match=r"'MOVE 400.000' failed: 3 position must be in \[0, 300.000\] mm"):
            table.move(400)


@pytest.mark.parametrize("fault", ["no_reply", "garbage", "partial"])
def test_lost_or_garbled_replies_are_retried_within_the_timeout(fault):
    with RigEmulator(fault=fault, fault_after=4) as emu:  # ID?, CFG?, HOME, then the faulty POS?
        with XYTable(emu.url, timeout=0.5, retries=2) as table:
            table.home()
            t0 = time.monotonic()
            assert table.position() == 0.0  # answered on the retry
            assert time.monotonic() - t0 < 2.0


def test_unsafe_command_without_reply_fails_clearly():
    with RigEmulator(fault="no_reply", fault_after=3) as emu, XYTable(emu.url, timeout=0.4, retries=2) as table:
        t0 = time.monotonic()
        with pytest.raises(RigError, match=r"'STOP' failed: no complete reply within 0.4 s"):
            table.stop()  # not retried: STOP is not safe to repeat blindly
        assert time.monotonic() - t0 < 2.0


def test_disconnect_mid_sweep_is_one_clear_error_not_a_hang():
    with RigEmulator(fault="disconnect", fault_after=6) as emu, XYTable(emu.url, timeout=0.5, retries=1) as table:
        table.home()
        table.move(30)  # POS? + MOVE: commands 4 and 5
        t0 = time.monotonic()
        with pytest.raises(RigError, match="connection lost|no complete reply"):
            table.move(60)
        assert time.monotonic() - t0 < 3.0


def test_limit_switch_hit_during_a_move():
    with RigEmulator(fault="limit", limit_mm=50.0, start_mm=20.0) as emu, XYTable(emu.url, timeout=1.0) as table:
        table.home()
        with pytest.raises(RigError, match=r"6 limit switch hit at 49.500 mm: HOME again"):
            table.move(100)


def test_unreachable_port_and_not_our_firmware():
    with pytest.raises(RigError, match="cannot open"):
        XYTable("socket://127.0.0.1:1", timeout=0.3)
    with pytest.raises(RigError, match=r"'ID\?' failed: garbled reply \(reply 'ID\?'\)"):
        XYTable("loop://", timeout=0.2, retries=0)  # a loopback echoes the command: not an OK/ERR line
