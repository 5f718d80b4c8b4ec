"""Child processes: they log where their parent logs, and their failure reaches it with its traceback.

A child that fails sends a `ChildFailure` on whatever channel it has to its parent (a queue, a pipe)
instead of printing its traceback; the parent logs the traceback at ERROR and raises an error naming the
exception. So the traceback lands in the run's log (`--log-file`), beside the parent's own records.
"""

from __future__ import annotations

import logging
import traceback
from collections.abc import Callable
from dataclasses import dataclass

from dualtwin.runtime.logs import LogSettings, configure_logging, current_log_settings


@dataclass(frozen=True)
class ChildFailure:
    """A child process's exception as it reaches the parent (plain strings: it crosses a pipe)."""

    process: str  # what failed, as the parent names it in its error: "remote side"
    exception: str  # the exception's line: "RuntimeError: the robot is gone"
    traceback: str  # the formatted traceback, the exception's line last

    @classmethod
    def capture(cls, process: str, exc: BaseException) -> ChildFailure:
        """Return the failure of `exc`, caught in the child."""
        message = str(exc).strip()
        return cls(
            process=process,
            exception=f"{type(exc).__name__}: {message.splitlines()[0]}" if message else type(exc).__name__,
            traceback="".join(traceback.format_exception(type(exc), exc, exc.__traceback__)),
        )

    def log(self, logger: logging.Logger) -> None:
        """Log the failure with its traceback at ERROR (in the parent)."""
        logger.error("%s failed: %s\n%s", self.process, self.exception, self.traceback.rstrip())


def logged_target(target: Callable[..., object], *args: object) -> tuple[Callable[..., None], tuple]:
    """Return (target, args) for a child Process that logs as this process does, then calls target(*args).

    The target and its arguments must be picklable (a module-level function): they cross to the child in
    a pipe (runtime/child_start.py).
    """
    return _run_logged, (current_log_settings(), target, args)


def _run_logged(settings: LogSettings | None, target: Callable[..., object], args: tuple) -> None:
    if settings is not None:
        configure_logging(settings)
    target(*args)
