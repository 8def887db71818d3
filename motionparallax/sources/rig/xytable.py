"""``XYTable``: the host's driver for the XY-table firmware (protocol in ``firmware/xytable/controller.h``).

Opened with ``serial.serial_for_url``, so a device path (``/dev/ttyACM0``), ``socket://host:port``
(the emulator), ``rfc2217://`` or ``loop://`` all work.  Every read and write is bounded by a timeout;
commands that are safe to repeat (queries, HOME, absolute MOVE) are retried after a timeout or a
garbled reply; every failure is one :class:`RigError` naming the command and the reply.  Used as a
context manager, it sends STOP and closes the port on exit.
"""

from __future__ import annotations

import time

import serial

SAFE_TO_REPEAT = ("ID?", "CFG?", "POS?", "HOME", "MOVE")


class RigError(RuntimeError):
    """A command the rig did not carry out; ``command`` and ``reply`` say which and what came back."""

    def __init__(self, command: str, reply: str | None, why: str) -> None:
        self.command, self.reply = command, reply
        super().__init__(f"XY table: {command!r} failed: {why}" + (f" (reply {reply!r})" if reply else ""))


class XYTable:
    """Args:
        url: a serial device or pyserial URL.

    Keyword Args:
        baudrate: the sketch's (115200).
        timeout: seconds any one reply may take; moves get ``timeout + distance / speed``.
        retries: extra tries of a command that is safe to repeat.
    """

    def __init__(self, url: str, *, baudrate: int = 115200, timeout: float = 2.0, retries: int = 2) -> None:
        self.url, self.timeout, self.retries = url, float(timeout), int(retries)
        try:
            self.port = serial.serial_for_url(url, baudrate=baudrate, timeout=self.timeout, write_timeout=self.timeout)
        except (serial.SerialException, ValueError) as e:
            raise RigError("open", None, f"cannot open {url}: {e}") from e
        self.speed_mm_s = None
        ident = self.command("ID?")
        if not ident.startswith("ID motionparallax-xytable"):
            raise RigError("ID?", ident, "not a motionparallax XY table")
        cfg = dict(kv.split("=") for kv in self.command("CFG?").split()[1:])
        self.steps_per_mm, self.travel_mm = float(cfg["steps_per_mm"]), float(cfg["travel_mm"])
        self.speed_mm_s = float(cfg["speed_mm_s"])

    # --- protocol -----------------------------------------------------------------------------
    def _readline(self, command: str, deadline: float) -> str:
        buf = b""
        while time.monotonic() < deadline:
            try:
                chunk = self.port.readline()
            except serial.SerialException as e:
                raise RigError(command, buf.decode(errors="replace") or None, f"connection lost: {e}") from e
            buf += chunk
            if buf.endswith(b"\n"):
                break
            if not chunk and self.port.in_waiting == 0 and self._closed():
                raise RigError(command, buf.decode(errors="replace") or None, "connection lost")
        else:
            raise TimeoutError(buf.decode(errors="replace"))
        try:
            return buf.decode("ascii").strip()
        except UnicodeDecodeError:
            raise ValueError(buf) from None

    def _closed(self) -> bool:
        sock = getattr(self.port, "_socket", None)
        if sock is None:
            return False
        try:
            import socket

            data = sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT)
            return data == b""
        except BlockingIOError:
            return False
        except OSError:
            return True

    def command(self, line: str, wait: float | None = None) -> str:
        """Send one command line; return the reply after ``OK``; raise :class:`RigError` on ``ERR`` or failure."""
        word = line.split()[0]
        tries = 1 + (self.retries if word in SAFE_TO_REPEAT else 0)
        last = None
        for attempt in range(tries):
            try:
                self.port.reset_input_buffer()
                self.port.write((line + "\n").encode("ascii"))
                self.port.flush()
                reply = self._readline(line, time.monotonic() + (wait or self.timeout))
            except serial.SerialTimeoutException as e:
                last = RigError(line, None, f"write timed out after {self.timeout} s: {e}")
                continue
            except serial.SerialException as e:
                raise RigError(line, None, f"connection lost: {e}") from e
            except TimeoutError as e:
                last = RigError(
                    line,
                    str(e) or None,
                    f"no complete reply within {wait or self.timeout:.1f} s"
                    + (f" after {attempt + 1} tries" if tries > 1 else ""),
                )
                continue
            except ValueError as e:
                last = RigError(line, repr(e.args[0]), "garbled reply")
                continue
            if reply.startswith("OK "):
                return reply[3:]
            if reply.startswith("ERR "):
                raise RigError(line, reply, reply[4:])
            last = RigError(line, reply, "garbled reply")
        raise last

    # --- motion ---------------------------------------------------------------------------------
    def _travel_time(self, mm: float) -> float:
        return self.timeout + (abs(mm) / self.speed_mm_s if self.speed_mm_s else 0.0)

    def home(self) -> float:
        return float(self.command("HOME", wait=self._travel_time(self.travel_mm + 10)).split()[1])

    def move(self, mm: float) -> float:
        """Absolute move to ``mm``; returns the position reached."""
        here = self.position()
        return float(self.command(f"MOVE {mm:.3f}", wait=self._travel_time(mm - here)).split()[1])

    def position(self) -> float:
        return float(self.command("POS?").split()[1])

    def stop(self) -> None:
        self.command("STOP")

    def close(self) -> None:
        self.port.close()

    def __enter__(self) -> XYTable:
        return self

    def __exit__(self, *exc) -> None:
        try:
            if self.port.is_open:
                self.port.write(b"STOP\n")  # best effort: leave the axis still
                self.port.flush()
        except (serial.SerialException, OSError):
            pass
        finally:
            self.close()
