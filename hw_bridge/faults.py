"""A channel that misbehaves on purpose: latency, jitter, lost and damaged frames, a cut cable.

``FaultyChannel(inner, ...)`` wraps the device's end of a link and is itself a ``Channel``, so
``SimulatedDevice`` uses it unchanged. Its faults apply to what the device sends (one frame
per ``send``):

* ``latency_s ± jitter_s`` (uniform, never negative): each frame waits in a delay queue. Frames
  keep their order (a serial line cannot reorder), so a frame's release time is at least the
  one before it. No extra thread: the queue is drained on the owner's own calls. ``send``
  releases what is due, and ``recv`` waits on the inner channel only until the next frame is
  due, releases it, and goes on waiting. A frame is therefore late by the time the owner takes
  to call again, at most: a device that calls ``recv`` every tick keeps it under a tick.
* ``drop``: that fraction of frames is never sent.
* ``corrupt``: that fraction has one byte (at a random place) flipped to a random other value.
* ``cut()`` / ``restore()``: a disconnected cable. While cut, nothing is sent (frames still in
  the delay queue are lost too) and everything received is discarded; ``recv`` still waits
  its timeout, as a quiet line would.

The faults are drawn from ``random.Random(seed)``: a seeded run repeats exactly.
"""

from __future__ import annotations

import collections
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from .channel import Channel, UdpChannel
from .errors import ChannelError


@dataclass(frozen=True)
class FaultCounters:
    """What a ``FaultyChannel`` did to the frames (a snapshot)."""

    frames: int = 0  # sends asked for
    sent: int = 0  # frames passed to the inner channel
    dropped: int = 0  # lost to ``drop``
    corrupted: int = 0  # damaged by ``corrupt`` (and sent)
    cut_sends: int = 0  # lost because the cable was cut (queued frames included)
    cut_receives: int = 0  # received chunks discarded while cut
    send_errors: int = 0  # due frames the inner channel refused when released by ``recv``
    queued: int = 0  # waiting in the delay queue now


class FaultyChannel(Channel):
    """``inner`` with faults on its outgoing frames (see the module docstring). Closing it
    closes ``inner``."""

    def __init__(
        self,
        inner: Channel,
        latency_s: float = 0.0,
        jitter_s: float = 0.0,
        drop: float = 0.0,
        corrupt: float = 0.0,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        for name, value in (("drop", drop), ("corrupt", corrupt)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a fraction in 0..1, got {value!r}")
        for name, value in (("latency_s", latency_s), ("jitter_s", jitter_s)):
            if not value >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        self.inner = inner
        self.latency_s = latency_s
        self.jitter_s = jitter_s
        self.drop = drop
        self.corrupt = corrupt
        self.clock = clock
        self._random = random.Random(seed)
        self._queue: collections.deque[tuple[float, bytes]] = collections.deque()
        self._lock = threading.Lock()
        self._cut = False
        self._counts = {k: 0 for k in FaultCounters.__dataclass_fields__ if k != "queued"}
        super().__init__(inner.url)

    @property
    def datagram(self) -> bool:
        """Whether each recv is one whole datagram (as the inner channel's)."""
        inner_says = getattr(self.inner, "datagram", None)
        return bool(inner_says) if inner_says is not None else isinstance(self.inner, UdpChannel)

    @property
    def is_cut(self) -> bool:
        return self._cut

    @property
    def counters(self) -> FaultCounters:
        with self._lock:
            return FaultCounters(**self._counts, queued=len(self._queue))

    def cut(self) -> None:
        """Disconnect the cable: nothing passes, in either direction, until ``restore()``."""
        with self._lock:
            self._cut = True
            self._counts["cut_sends"] += len(self._queue)
            self._queue.clear()

    def restore(self) -> None:
        """Reconnect the cable."""
        with self._lock:
            self._cut = False

    # --- the Channel hooks --------------------------------------------------------------------

    def _send(self, data: bytes) -> None:
        now = self.clock()
        with self._lock:
            self._counts["frames"] += 1
            if self._cut:
                self._counts["cut_sends"] += 1
                return
            rnd = self._random
            if rnd.random() < self.drop:
                self._counts["dropped"] += 1
                return
            if data and rnd.random() < self.corrupt:
                damaged = bytearray(data)
                k = rnd.randrange(len(damaged))
                damaged[k] ^= rnd.randrange(1, 256)
                data = bytes(damaged)
                self._counts["corrupted"] += 1
            delay = self.latency_s
            if self.jitter_s > 0.0:
                delay += rnd.uniform(-self.jitter_s, self.jitter_s)
            due = now + max(0.0, delay)
            if self._queue:
                due = max(due, self._queue[-1][0])
            self._queue.append((due, data))
        self._release(now, raise_errors=True)

    def _recv(self, timeout_s: float) -> bytes:
        deadline = self.clock() + timeout_s
        while True:
            now = self.clock()
            self._release(now)
            wait = deadline - now
            with self._lock:
                if self._queue:
                    wait = min(wait, self._queue[0][0] - now)
            data = self.inner.recv(max(0.0, wait))
            if data and self._cut:
                with self._lock:
                    self._counts["cut_receives"] += 1
                data = b""
            if data or self.clock() >= deadline:
                self._release(self.clock())
                return data

    def _release(self, now: float, raise_errors: bool = False) -> None:
        """Send every queued frame that is due by ``now``. A frame the inner channel refuses
        is lost; the error reaches the caller of ``send`` (``recv`` only counts it)."""
        while True:
            with self._lock:
                if not self._queue or self._queue[0][0] > now:
                    return
                _, frame = self._queue.popleft()
            try:
                self.inner.send(frame)
            except ChannelError:
                with self._lock:
                    self._counts["send_errors"] += 1
                if raise_errors:
                    raise
                continue
            with self._lock:
                self._counts["sent"] += 1

    def _interrupt(self) -> None:
        self.inner.close()  # cuts short a recv blocked in the inner channel

    def _close(self) -> None:
        self.inner.close()
        with self._lock:
            self._queue.clear()
