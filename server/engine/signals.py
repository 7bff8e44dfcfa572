"""SIGINT and SIGTERM as a request to stop, safe however many come and whenever they come.

A Python signal handler runs in the main thread between two bytecodes of whatever it
interrupted. One that calls ``threading.Event.set`` takes the Event's lock, and so deadlocks
when the code it interrupted holds that lock: another handler inside ``set`` (a second
signal), or the main thread inside ``Event.wait``. An engine whose server was SIGKILLed
received two SIGTERMs that way and hung for good, its handler waiting on itself.

Here the handler does nothing at all. ``signal.set_wakeup_fd`` writes each signal's number to a
pipe (in C, with no lock), and a thread of its own reads the pipe and calls ``stop``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable, Iterator
from types import FrameType

STOPPING = (signal.SIGINT, signal.SIGTERM)
_CLOSE = b"\x00"  # not a signal number: the watcher's cue to end


@contextlib.contextmanager
def stop_on_signals(stop: Callable[[], None], then_ignore: bool = False) -> Iterator[None]:
    """While inside, SIGINT or SIGTERM calls ``stop`` on the watcher thread (each signal once;
    ``stop`` must tolerate being called again). Only the main thread can install handlers:
    elsewhere (as in tests) nothing is installed. On the way out the handlers are put back;
    with ``then_ignore`` (a command's main), once one has come the process is stopping and the
    two are ignored instead, so that more of them (a burst of SIGTERMs) cannot kill it halfway
    through its cleanup."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)  # (the wakeup fd must never block the signal's delivery)
    numbers = {int(s) for s in STOPPING}

    def watch() -> None:
        while True:
            data = os.read(read_fd, 64)
            if not data or _CLOSE in data:
                return
            if numbers.intersection(data):
                stop()

    received: list[int] = []

    def note(signum: int, frame: FrameType | None) -> None:
        # the pipe carries the signal to the watcher; here only a lock-free note (a handler
        # may run inside another run of itself: an Event's lock would deadlock)
        received.append(signum)

    watcher = threading.Thread(target=watch, name="signals", daemon=True)
    watcher.start()
    saved = {sig: signal.signal(sig, note) for sig in STOPPING}
    old_fd = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    try:
        yield
    finally:
        signal.set_wakeup_fd(old_fd)
        for sig, handler in saved.items():
            signal.signal(sig, signal.SIG_IGN if received and then_ignore else handler)
        os.write(write_fd, _CLOSE)
        watcher.join(5.0)
        os.close(write_fd)
        os.close(read_fd)
