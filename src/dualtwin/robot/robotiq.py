"""The Robotiq 2F-85 on a UR, through the Robotiq Grippers URCap's socket (TCP port 63352 of the robot).

The URCap answers ASCII lines: `GET VAR` → `VAR value`, `SET VAR value [VAR value …]` → `ack`. The variables
used here (Robotiq 2F-85 instruction manual, its registers; the URCap's socket names them): ACT
(activation, 1 active), GTO (go to the requested position), POS (requested on SET, actual on GET, 0 open –
255 closed), SPE and FOR (speed and force, 0–255), STA (gripper status, 3 = activation complete), FLT (fault
code, 0 none).

A socket round trip takes milliseconds, more than a servo tick has, so the servo loop never waits on it:
`command()` leaves the newest position for a worker thread (newest wins: an old position that was never
sent is dropped), which sends it and reads the jaws' position back, and `position` is the last one read.
A failure in that thread is kept and raised as a DeviceError by the next `command()` or `position` read.
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import threading
from dataclasses import dataclass

from dualtwin.errors import ConfigError, DeviceError
from dualtwin.runtime.clock import REAL_CLOCK, Clock

ROBOTIQ_PORT = 63352
STATUS_ACTIVATED = 3
logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class RobotiqSocketConfig:
    """How to reach and drive the gripper: the robot's address, speed and force (Robotiq's 0–255 scale)."""

    host: str
    port: int = ROBOTIQ_PORT
    speed: int = 255  # full speed: the jaws are a pen holder here, not a delicate grasp
    force: int = 100  # 0–255; a firm hold on a 14 mm pen without crushing it
    timeout_s: float = 2.0  # one request's answer
    activate_timeout_s: float = 10.0  # activation opens and closes the jaws fully: a few seconds
    poll_s: float = 0.05  # how often the worker reads the jaws' position while no command waits

    def __post_init__(self) -> None:
        if not self.host:
            raise ConfigError("RobotiqSocketConfig.host must be the robot's address, got an empty string")
        if not 0 < self.port < 65536:
            raise ConfigError(f"RobotiqSocketConfig.port must be a TCP port, got {self.port!r}")
        for name in ("speed", "force"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 255:
                raise ConfigError(f"RobotiqSocketConfig.{name} must be an integer in [0, 255], got {value!r}")
        for name in ("timeout_s", "activate_timeout_s", "poll_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 < value <= 60):
                raise ConfigError(
                    f"RobotiqSocketConfig.{name} must be a duration in (0, 60] s, got {value!r}"
                )


class RobotiqSocketGripper:
    """The gripper through the URCap's socket (module doc): connect, command, position, close."""

    def __init__(self, config: RobotiqSocketConfig, clock: Clock = REAL_CLOCK) -> None:
        self.config = config
        self._clock = clock
        self._sock: socket.socket | None = None
        self._buffer = b""
        self._wake = threading.Condition()
        self._pending: int | None = None
        self._position = 0.0
        self._error: BaseException | None = None
        self._closing = False
        self._worker: threading.Thread | None = None
        self.commands_sent = 0

    def connect(self) -> None:
        """Reach the URCap, activate the gripper if it is not, set speed and force; start the worker."""
        if self._sock is not None:
            return
        c = self.config
        try:
            self._sock = socket.create_connection((c.host, c.port), timeout=c.timeout_s)
        except OSError as exc:
            raise DeviceError(
                f"no Robotiq gripper answers on {c.host}:{c.port} ({exc}): install and enable the Robotiq "
                "Grippers URCap on the robot, or run without a gripper (gripper 'none': gripper commands "
                "are then not supported and ignored)"
            ) from exc
        try:
            if self._get("ACT") != 1 or self._get("STA") != STATUS_ACTIVATED:
                self._set(ACT=0)
                self._set(ACT=1)
                deadline_s = self._clock.now() + c.activate_timeout_s
                while self._get("STA") != STATUS_ACTIVATED:
                    if self._clock.now() > deadline_s:
                        raise DeviceError(
                            f"the Robotiq gripper on {c.host} did not finish activating within "
                            f"{c.activate_timeout_s} s (status {self._get('STA')}, fault {self._get('FLT')})"
                        )
                    self._clock.sleep(0.05)
            self._set(SPE=c.speed, FOR=c.force)
            self._position = float(self._get("POS"))
        except BaseException:
            self._disconnect()
            raise
        self._closing = False
        self._worker = threading.Thread(target=self._work, name="robotiq-socket", daemon=True)
        self._worker.start()

    def close(self) -> None:
        """Stop the worker and close the socket; idempotent. The jaws stay where they are."""
        with self._wake:
            self._closing = True
            self._wake.notify()
        if self._worker is not None:
            self._worker.join(timeout=self.config.timeout_s + 1.0)
            self._worker = None
        self._disconnect()

    def command(self, position: int) -> None:
        """Ask for jaw position 0 (open) – 255 (closed); returns at once (the worker sends it)."""
        self._raise_failure()
        with self._wake:
            self._pending = int(position)
            self._wake.notify()

    @property
    def position(self) -> float:
        """The jaws' position as last read, 0 (open) – 255 (closed); DeviceError if the worker failed."""
        self._raise_failure()
        return self._position

    # --- internals -------------------------------------------------------------------------------
    def _raise_failure(self) -> None:
        if self._error is not None:
            raise DeviceError(
                f"the Robotiq gripper on {self.config.host}:{self.config.port} failed: {self._error}"
            ) from self._error

    def _work(self) -> None:
        last_sent: int | None = None
        while True:
            with self._wake:
                if self._pending is None and not self._closing:
                    self._wake.wait(self.config.poll_s)
                if self._closing:
                    return
                pending, self._pending = self._pending, None
            try:
                if pending is not None and pending != last_sent:
                    self._set(POS=pending, GTO=1)
                    last_sent = pending
                    self.commands_sent += 1
                self._position = float(self._get("POS"))
            except (OSError, DeviceError) as exc:
                self._error = exc
                logger.error("the Robotiq gripper's socket failed: %s", exc)
                return

    def _disconnect(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None
            self._buffer = b""

    def _request(self, line: str) -> str:
        if self._sock is None:
            raise DeviceError("the Robotiq gripper is not connected: call connect() first")
        self._sock.sendall(line.encode() + b"\n")
        while b"\n" not in self._buffer:
            chunk = self._sock.recv(1024)
            if not chunk:
                raise DeviceError(f"the Robotiq URCap on {self.config.host} closed its socket")
            self._buffer += chunk
        answer, self._buffer = self._buffer.split(b"\n", 1)
        return answer.decode(errors="replace").strip()

    def _get(self, name: str) -> int:
        answer = self._request(f"GET {name}")
        words = answer.split()
        if len(words) != 2 or words[0] != name or not words[1].lstrip("-").isdigit():
            raise DeviceError(f"the Robotiq URCap answered {answer!r} to GET {name}")
        return int(words[1])

    def _set(self, **values: int) -> None:
        line = "SET " + " ".join(f"{name} {value}" for name, value in values.items())
        answer = self._request(line)
        if answer != "ack":
            raise DeviceError(f"the Robotiq URCap answered {answer!r} to {line!r}")
