"""One page controls the robot at a time; every other page watches.

The first page to connect while no page controls takes control; a watching page may take control only
while it is free (the controller released it, or left). A page that leaves hands control back: it goes
to no one, so a second operator cannot inherit a moving robot without choosing to.
"""

from __future__ import annotations

import threading
from collections.abc import Callable


class ControlArbiter:
    """Who controls: a client id or None. Thread-safe (viser calls handlers from a thread pool).

    `on_change(old, new)` is called, outside the lock, after every change of controller.
    """

    def __init__(self, on_change: Callable[[int | None, int | None], None] | None = None):
        self._lock = threading.Lock()
        self._controller: int | None = None
        self._watchers: set[int] = set()
        self._on_change = on_change

    @property
    def controller(self) -> int | None:
        """Return the id of the controlling page, or None while control is free."""
        with self._lock:
            return self._controller

    def controls(self, client_id: int) -> bool:
        """Return whether `client_id` is the controlling page."""
        with self._lock:
            return self._controller == client_id

    def clients(self) -> set[int]:
        """Return the ids of every connected page."""
        with self._lock:
            return set(self._watchers)

    def connected(self, client_id: int) -> bool:
        """Register a page; it takes control if control is free and it is the only page. Return whether."""
        with self._lock:
            self._watchers.add(client_id)
            take = self._controller is None and len(self._watchers) == 1
        return self.take(client_id) if take else False

    def take(self, client_id: int) -> bool:
        """Give control to `client_id` if it is free (or already its); return whether it controls now."""
        with self._lock:
            if client_id not in self._watchers:
                return False
            if self._controller == client_id:
                return True
            if self._controller is not None:
                return False
            old, self._controller = self._controller, client_id
        self._changed(old, client_id)
        return True

    def release(self, client_id: int) -> bool:
        """Free control if `client_id` holds it; return whether it did."""
        with self._lock:
            if self._controller != client_id:
                return False
            self._controller = None
        self._changed(client_id, None)
        return True

    def disconnected(self, client_id: int) -> None:
        """Forget a page; control becomes free if it held it."""
        with self._lock:
            self._watchers.discard(client_id)
            held = self._controller == client_id
            if held:
                self._controller = None
        if held:
            self._changed(client_id, None)

    def _changed(self, old: int | None, new: int | None) -> None:
        if self._on_change is not None:
            self._on_change(old, new)
