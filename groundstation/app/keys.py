"""Single-key operator commands at a terminal (the live view's keys).

:class:`KeyReader` puts the terminal in cbreak mode (keys arrive one at a time, unechoed; Ctrl-C
still raises SIGINT), reads stdin on a daemon thread, and calls the action bound to each key.
It does nothing when stdin is not a terminal (a pipe, CI, ``--headless`` runs). The terminal's
mode is restored on :meth:`KeyReader.stop` and at exit.

Emergency stop needs the key twice within ``confirm_s`` (a single stray capital ``E`` does not
cut motors): the first press only arms it, and says so.
"""

from __future__ import annotations

import atexit
import logging
import os
import select
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger("groundstation.keys")


@dataclass(frozen=True)
class KeyAction:
    key: str
    label: str
    run: Callable[[], object]
    """Returns the agents it acted on (a list), or a sentence saying what it did (a string)."""
    confirm: bool = False
    """Needs the key twice within :attr:`KeyReader.confirm_s`."""


def help_line(actions: list[KeyAction]) -> str:
    """``h hold · r resume · l land · E E emergency stop``."""
    return " · ".join(f"{a.key} {a.key} {a.label}" if a.confirm else f"{a.key} {a.label}" for a in actions)


class KeyReader:
    """Calls ``actions`` as their keys are pressed; ``say(text)`` reports what was done."""

    confirm_s = 2.0

    def __init__(self, actions: list[KeyAction], say: Callable[[str], None], stream=None) -> None:
        self.actions = {a.key: a for a in actions}
        self.say = say
        self.stream = stream if stream is not None else sys.stdin
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._saved: list | None = None
        self._armed: dict[str, float] = {}

    @property
    def active(self) -> bool:
        return self._thread is not None

    def start(self) -> bool:
        """Start reading keys (False, and nothing happens, when stdin is not a terminal)."""
        try:
            fd = self.stream.fileno()
        except (AttributeError, OSError, ValueError):
            return False
        if not os.isatty(fd):
            return False
        try:
            import termios
            import tty

            self._saved = termios.tcgetattr(fd)
            tty.setcbreak(fd)
        except Exception as exc:  # noqa: BLE001 - no key control, the run goes on
            log.warning("no operator keys: cannot set the terminal to cbreak mode: %s", exc)
            return False
        atexit.register(self.stop)
        self._thread = threading.Thread(target=self._loop, args=(fd,), name="operator-keys", daemon=True)
        self._thread.start()
        return True

    def stop(self) -> None:
        self._stop.set()
        th = self._thread
        if th is not None and th is not threading.current_thread():
            th.join(0.5)  # so that the next reader of the terminal gets the next key, not this one
        saved, self._saved = self._saved, None
        if saved is not None:
            try:
                import termios

                termios.tcsetattr(self.stream.fileno(), termios.TCSADRAIN, saved)
            except Exception:  # noqa: BLE001 - best effort at exit
                pass

    def _loop(self, fd: int) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([fd], [], [], 0.2)
                if not ready:
                    continue
                ch = os.read(fd, 1).decode("utf-8", "replace")
            except OSError:
                return
            if ch:
                self.press(ch)

    def press(self, ch: str, now_s: float | None = None) -> None:
        """Act on one key (also for tests)."""
        action = self.actions.get(ch)
        if action is None:
            return
        now = time.monotonic() if now_s is None else now_s
        if action.confirm:
            armed = self._armed.pop(ch, None)
            if armed is None or now - armed > self.confirm_s:
                self._armed[ch] = now
                self.say(f"press {ch} again within {self.confirm_s:g} s for {action.label}")
                return
        try:
            result = action.run()
        except Exception as exc:
            log.exception("operator key %r (%s) failed", ch, action.label)
            self.say(f"{action.label}: failed: {exc}")
            return
        if isinstance(result, str):  # an action that says itself what it did
            self.say(f"{action.label}: {result}")
            return
        done = ", ".join(result) if isinstance(result, list | tuple) else ""
        self.say(f"{action.label}: {done or 'nothing to do'}")


def operator_actions(host) -> list[KeyAction]:
    """The live view's keys for a :class:`~groundstation.drivers.host.DriverHost`: hold, resume,
    land, emergency stop (twice). Ctrl-C stays the way to end the run (hold, then land)."""

    def estop() -> list[str]:
        return [aid for aid, r in host.emergency_stop_all("operator key E E").items() if r.ok]

    return [
        KeyAction("h", "hold", lambda: host.operator_hold("operator key h")),
        KeyAction("r", "resume", lambda: host.resume("operator key r")),
        KeyAction("l", "land", lambda: host.operator_land("operator key l")),
        KeyAction("E", "emergency stop", estop, confirm=True),
    ]
