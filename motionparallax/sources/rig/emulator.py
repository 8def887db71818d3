"""The XY table without the hardware: the firmware's own C++ logic, compiled for the host, served on TCP.

:func:`build_host_firmware` compiles ``firmware/xytable/host_main.cpp`` (which includes the sketch's
``controller.h`` against a simulated axis) with ``$CXX`` or the system's ``g++``, once per source version,
compiler and flags, into the package's private build cache (:mod:`motionparallax.accel.build_cache`).
:class:`RigEmulator` runs it as a subprocess and bridges it to a local TCP port, so a driver
opens it as ``socket://127.0.0.1:PORT`` with ``serial.serial_for_url`` exactly as it would a device.
Faults can be injected on the reply path (see :data:`FAULTS`).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import threading
from pathlib import Path

from motionparallax.accel.build_cache import BuildError, cached_build

FIRMWARE = Path(__file__).resolve().parent / "firmware" / "xytable"

#: ``no_reply``: swallow the reply to the ``fault_after``-th command; ``garbage``: replace it with noise;
#: ``partial``: send only its first half, no newline; ``disconnect``: close the connection instead of
#: answering; ``limit``: the limit switch also closes at ``limit_mm`` of travel (something in the way).
FAULTS = ("no_reply", "garbage", "partial", "disconnect", "limit")


FLAGS = ["-O2", "-Wall"]


def build_host_firmware() -> Path:
    """Compile the host build of the firmware with ``$CXX`` (else ``g++``/``c++``), cached by its sources, the
    compiler and the flags (:func:`~motionparallax.accel.build_cache.cached_build`); returns the executable."""
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        raise RuntimeError("the XY-table emulator compiles the firmware with g++: install it (apt-get install g++)")
    command = [cxx, *FLAGS, str(FIRMWARE / "host_main.cpp")]
    # The headers host_main.cpp includes, and the command: cached_build keys its paths and compiler by content.
    key = b"".join(p.name.encode() + b"\0" + p.read_bytes() + b"\0" for p in sorted(FIRMWARE.glob("*.h")))
    try:
        return cached_build("xytable-host", key + " ".join(command).encode(), command)
    except BuildError as e:
        raise RuntimeError(f"compiling the firmware for the host failed: {e}") from e


class RigEmulator:
    """The compiled firmware on a simulated axis, served on ``127.0.0.1:port`` (one client at a time).

    Keyword Args:
        start_mm: where the carriage physically is at power-up (the firmware learns it only by homing).
        steps_per_mm, travel_mm, speed_mm_s: the axis, as the sketch's constants.
        time_scale: real seconds per simulated second of motion (0: moves complete at once).
        fault: one of :data:`FAULTS`, or None.
        fault_after: the fault hits the reply to this command (1-based) for the reply faults.
        limit_mm: where the ``limit`` fault closes the switch.
    """

    def __init__(
        self,
        *,
        start_mm: float = 37.5,
        steps_per_mm: float = 80.0,
        travel_mm: float = 300.0,
        speed_mm_s: float = 20.0,
        time_scale: float = 0.0,
        fault: str | None = None,
        fault_after: int = 1,
        limit_mm: float = 50.0,
    ) -> None:
        if fault is not None and fault not in FAULTS:
            raise ValueError(f"fault={fault!r}: choose one of {FAULTS}")
        self.fault, self.fault_after = fault, int(fault_after)
        args = [
            str(build_host_firmware()),
            str(start_mm),
            str(steps_per_mm),
            str(travel_mm),
            str(speed_mm_s),
            str(time_scale),
            str(limit_mm if fault == "limit" else -1),
        ]
        self.proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0)
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.commands = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.server.accept()
            except OSError:
                return
            with conn:
                self._session(conn)

    def _session(self, conn: socket.socket) -> None:
        up = threading.Thread(target=self._client_to_firmware, args=(conn,), daemon=True)
        up.start()
        buf = b""
        while True:
            chunk = self.proc.stdout.read(1)
            if not chunk:
                return
            buf += chunk
            if not buf.endswith(b"\n"):
                continue
            reply, buf = buf, b""
            self.commands += 1
            hit = self.fault in ("no_reply", "garbage", "partial", "disconnect") and self.commands == self.fault_after
            try:
                if not hit:
                    conn.sendall(reply)
                elif self.fault == "garbage":
                    conn.sendall(bytes([0xFF, 0x00, 0x13, 0xC3]) + b"#!~" + b"\r\n")
                elif self.fault == "partial":
                    conn.sendall(reply[: max(1, len(reply) // 2)])
                elif self.fault == "disconnect":
                    conn.shutdown(socket.SHUT_RDWR)
                    return
                # no_reply: nothing is sent
            except OSError:
                return

    def _client_to_firmware(self, conn: socket.socket) -> None:
        try:
            while True:
                data = conn.recv(256)
                if not data:
                    return
                self.proc.stdin.write(data)
        except (OSError, ValueError):
            return

    def close(self) -> None:
        self._stop.set()
        self.server.close()
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=5)

    def __enter__(self) -> RigEmulator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
