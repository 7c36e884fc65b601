"""Faults on the wire, on purpose: a relay between the simulated firmware and its pseudo-terminal.

``FaultyWire`` sits where the cable would be. It cuts each direction's byte stream into whole packets (at the
0x00 delimiters of ``docs/protocol.md`` section 2) and, per packet, drops it, corrupts one byte of it (a
random byte replaced by another random value), sends it twice, or holds it for a while (the line stalls: the
packets behind it wait too, so order is kept, as on a real serial line), each at its own rate; and it pulls the
cable (nothing passes either way) at given times for given durations. ``FaultSpec.parse`` reads the
``carotid sim-device --faults SPEC`` text, documented in the README:

    drop=1%,corrupt=1%                 both directions, per packet
    h2d.drop=0.02,d2h.dup=0.005        one direction (h2d: host to device, d2h: device to host)
    delay=1%:30ms                      1 % of packets held 30 ms
    pull=5s+300ms                      the cable out 5 s after the start, for 300 ms (repeatable)
    seed=7                             the random draws (default 0)
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import random
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

DIRECTIONS = ("h2d", "d2h")
_KINDS = ("drop", "corrupt", "dup", "delay")


@dataclass(frozen=True, kw_only=True)
class DirectionFaults:
    """Per-packet probabilities (0..1) in one direction, and how long a delayed packet is held."""

    drop: float = 0.0
    corrupt: float = 0.0
    dup: float = 0.0
    delay: float = 0.0
    delay_s: float = 0.03

    def __post_init__(self) -> None:
        for name in _KINDS:
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"link fault {name} must be a rate between 0 and 1 (or 0% to 100%), got {v!r}")
        if self.drop + self.corrupt + self.dup + self.delay > 1.0:
            raise ValueError("link faults: drop + corrupt + dup + delay exceed 100 % of the packets")
        if not (math.isfinite(self.delay_s) and 0.0 < self.delay_s <= 10.0):
            raise ValueError(f"link fault delay must hold a packet 0 to 10 s, got {self.delay_s!r} s")

    @property
    def any(self) -> bool:
        return any(getattr(self, k) > 0 for k in _KINDS)


@dataclass(frozen=True, kw_only=True)
class FaultSpec:
    h2d: DirectionFaults = field(default_factory=DirectionFaults)
    d2h: DirectionFaults = field(default_factory=DirectionFaults)
    pulls: tuple[tuple[float, float], ...] = ()
    """(start s after the wire starts, duration s): the cable is out, nothing passes either way."""
    seed: int = 0

    def __post_init__(self) -> None:
        for at, dur in self.pulls:
            if not (math.isfinite(at) and at >= 0 and math.isfinite(dur) and dur > 0):
                raise ValueError(f"link fault pull needs a start >= 0 s and a duration > 0 s, got {at}+{dur}")

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        """Read a SPEC such as ``drop=1%,h2d.corrupt=0.02,delay=1%:30ms,pull=5s+300ms,seed=3``."""
        per: dict[str, dict[str, float]] = {d: {} for d in DIRECTIONS}
        pulls: list[tuple[float, float]] = []
        seed = 0
        for raw in text.split(","):
            item = raw.strip()
            if not item:
                continue
            key, sep, value = item.partition("=")
            key, value = key.strip().lower(), value.strip()
            if not sep or not value:
                raise ValueError(f"link faults: {item!r} is not NAME=VALUE (e.g. drop=1%)")
            if key == "seed":
                try:
                    seed = int(value)
                except ValueError:
                    raise ValueError(f"link faults: seed must be an integer, got {value!r}") from None
                continue
            if key == "pull":
                at, plus, dur = value.partition("+")
                if not plus:
                    raise ValueError(f"link faults: pull needs START+DURATION (e.g. pull=5s+300ms), got {value!r}")
                pulls.append((_duration(at, "pull start"), _duration(dur, "pull duration")))
                continue
            direction, dot, kind = key.rpartition(".")
            targets = [direction] if dot else list(DIRECTIONS)
            if dot and direction not in DIRECTIONS:
                raise ValueError(f"link faults: direction {direction!r} is not h2d or d2h in {item!r}")
            if kind not in _KINDS:
                raise ValueError(f"link faults: unknown fault {kind!r} in {item!r}; faults are "
                                 f"{', '.join(_KINDS)}, pull and seed")
            rate_text, colon, hold = value.partition(":")
            if colon and kind != "delay":
                raise ValueError(f"link faults: only delay takes RATE:DURATION, got {item!r}")
            rate = _rate(rate_text, item)
            for d in targets:
                per[d][kind] = rate
                if colon:
                    per[d]["delay_s"] = _duration(hold, "delay")
        return cls(h2d=DirectionFaults(**per["h2d"]), d2h=DirectionFaults(**per["d2h"]), pulls=tuple(pulls),
                   seed=seed)

    def describe(self) -> str:
        parts = []
        for d in DIRECTIONS:
            f: DirectionFaults = getattr(self, d)
            got = [f"{k} {getattr(f, k):.1%}" for k in _KINDS if getattr(f, k) > 0]
            if f.delay > 0:
                got[-1] += f" ({f.delay_s * 1e3:g} ms)"
            if got:
                parts.append(f"{d}: " + ", ".join(got))
        parts += [f"pull at {a:g} s for {b * 1e3:g} ms" for a, b in self.pulls]
        return "; ".join(parts) or "none"


def _rate(text: str, item: str) -> float:
    t = text.strip()
    try:
        return float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    except ValueError:
        raise ValueError(f"link faults: {text!r} is not a rate (0.01 or 1%) in {item!r}") from None


def _duration(text: str, what: str) -> float:
    t = text.strip().lower()
    try:
        if t.endswith("ms"):
            return float(t[:-2]) / 1000.0
        return float(t[:-1]) if t.endswith("s") else float(t)
    except ValueError:
        raise ValueError(f"link faults: {what} {text!r} is not a duration (300ms, 0.3s or 0.3)") from None


@dataclass
class DirectionStats:
    packets: int = 0
    dropped: int = 0
    corrupted: int = 0
    duplicated: int = 0
    delayed: int = 0
    pulled: int = 0
    """Packets lost because the cable was out."""
    overflow_bytes: int = 0
    """Bytes the far side did not take (nobody reading): lost, as on a UART."""


class _Direction:
    """One direction: splits bytes into packets, decides each packet's fate, releases them in order."""

    def __init__(self, name: str, faults: DirectionFaults, rng: random.Random) -> None:
        self.name = name
        self.faults = faults
        self.rng = rng
        self.stats = DirectionStats()
        self._partial = bytearray()
        self.queue: deque[tuple[float, bytes]] = deque()
        """(release time, bytes) in order: a held packet holds those behind it."""
        self._hold_until = 0.0

    def feed(self, data: bytes, now: float, pulled: bool) -> None:
        """Cut ``data`` into frames (bytes up to and including each 0x00) and queue their fates."""
        start = 0
        while True:
            i = data.find(b"\x00", start)
            if i < 0:
                self._partial += data[start:]
                return
            self._partial += data[start : i + 1]
            start = i + 1
            frame = bytes(self._partial)
            self._partial.clear()
            if frame == b"\x00":  # a bare delimiter (a packet's leading 0x00): passes with what follows
                self._emit(frame, now, pulled, count=False)
            else:
                self._emit(frame, now, pulled, count=True)

    def _emit(self, frame: bytes, now: float, pulled: bool, *, count: bool) -> None:
        if pulled:
            if count:
                self.stats.pulled += 1
            return
        f, release = self.faults, max(now, self._hold_until)
        if count:
            self.stats.packets += 1
            u = self.rng.random()
            if u < f.drop:
                self.stats.dropped += 1
                return
            u -= f.drop
            if u < f.corrupt and len(frame) > 1:
                self.stats.corrupted += 1
                k = self.rng.randrange(len(frame) - 1)  # a byte of the frame, not its closing delimiter
                b = bytearray(frame)
                b[k] = (b[k] + self.rng.randrange(1, 256)) & 0xFF
                frame = bytes(b)
            elif u < f.corrupt + f.dup:
                self.stats.duplicated += 1
                frame = frame + b"\x00" + frame  # the same packet again, delimited
            elif u < f.corrupt + f.dup + f.delay:
                self.stats.delayed += 1
                release = max(release, now + f.delay_s)
                self._hold_until = release
        self.queue.append((release, frame))


class FaultyWire:
    """The relay: ``device_fd`` is the firmware's end (attach it to the firmware), the other end is the pty
    master given to ``start``. One thread; ``stop()`` ends it."""

    def __init__(self, spec: FaultSpec) -> None:
        self.spec = spec
        rng = random.Random(spec.seed)
        self.h2d = _Direction("h2d", spec.h2d, random.Random(rng.random()))
        self.d2h = _Direction("d2h", spec.d2h, random.Random(rng.random()))
        self._dev, self._dev_peer = socket.socketpair()
        for s in (self._dev, self._dev_peer):
            s.setblocking(False)
        self._host_fd: int | None = None
        self._gen = 0
        self._seen_gen = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self.pulled_now = False
        self._extra_pulls: list[tuple[float, float]] = []
        """Pulls asked for while running (``pull_now``): (monotonic start, duration)."""
        self.pull_log: list[tuple[float, float]] = []
        """When the cable really went out and came back (host monotonic s; the end is nan while out)."""

    @property
    def device_fd(self) -> int:
        """The firmware's end of the wire (a socket: read and write it as the pty master)."""
        return self._dev_peer.fileno()

    def start(self, host_fd: int) -> None:
        with self._lock:
            self._host_fd = host_fd
        if self._thread is None:
            self._t0 = time.monotonic()
            self._thread = threading.Thread(target=self._run, name="faulty wire", daemon=True)
            self._thread.start()

    @property
    def running(self) -> bool:
        return self._thread is not None

    def set_host_fd(self, host_fd: int | None) -> None:
        """A new pty after a replug (or None while unplugged). Returns once the relay no longer uses the old
        descriptor, so the caller may close it."""
        with self._lock:
            self._host_fd = host_fd
            self._gen += 1
            gen = self._gen
        deadline = time.monotonic() + 0.5
        while self._thread is not None and self._seen_gen < gen and time.monotonic() < deadline:
            time.sleep(0.001)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._thread = None
        for s in (self._dev, self._dev_peer):
            with contextlib.suppress(OSError):
                s.close()

    def elapsed_s(self) -> float:
        return time.monotonic() - self._t0

    def pull_now(self, duration_s: float, after_s: float = 0.0) -> None:
        """Pull the cable ``after_s`` from now for ``duration_s`` (as a SPEC's pull, timed by the caller)."""
        if not (math.isfinite(duration_s) and duration_s > 0 and math.isfinite(after_s) and after_s >= 0):
            raise ValueError(f"pull_now needs a duration > 0 s and a delay >= 0 s, got {duration_s}, {after_s}")
        with self._lock:
            self._extra_pulls.append((time.monotonic() + after_s, duration_s))

    def _pulled(self, now: float) -> bool:
        t = now - self._t0
        return any(a <= t < a + d for a, d in self.spec.pulls) or any(
            a <= now < a + d for a, d in self._extra_pulls)

    def report(self) -> dict[str, object]:
        """Counts per direction and pull times, as plain data (it crosses from the firmware's process)."""
        from dataclasses import asdict

        return {"h2d": asdict(self.h2d.stats), "d2h": asdict(self.d2h.stats), "pull_log": list(self.pull_log),
                "summary": self.summary()}

    def summary(self) -> str:
        parts = []
        for d in (self.h2d, self.d2h):
            s = d.stats
            parts.append(f"{d.name} {s.packets} packets: {s.dropped} dropped, {s.corrupted} corrupted, "
                         f"{s.duplicated} duplicated, {s.delayed} delayed, {s.pulled} lost to pulls"
                         + (f", {s.overflow_bytes} bytes not taken (nobody reading)" if s.overflow_bytes else ""))
        return "; ".join(parts)

    def _run(self) -> None:
        from device.priority import raise_thread_priority

        raise_thread_priority("the faulty wire", fifo_priority=28)  # a cable keeps time whatever the host does
        dev = self._dev.fileno()
        while not self._stop.is_set():
            with self._lock:
                host = self._host_fd
                self._seen_gen = self._gen
            now = time.monotonic()
            pulled = self._pulled(now)
            if pulled != self.pulled_now:
                self.pulled_now = pulled
                if pulled:
                    self.pull_log.append((now, float("nan")))
                elif self.pull_log:
                    self.pull_log[-1] = (self.pull_log[-1][0], now)
                log.info("faulty wire: cable %s", "pulled" if pulled else "back")
            waits = [q[0][0] for q in (self.h2d.queue, self.d2h.queue) if q]
            timeout = 0.005 if not waits else max(0.0, min(min(waits) - now, 0.005))
            fds = [dev] + ([host] if host is not None else [])
            try:
                ready, _, _ = select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                time.sleep(0.002)
                continue
            now = time.monotonic()
            for fd in ready:
                data = _read(fd)
                if data:
                    (self.d2h if fd == dev else self.h2d).feed(data, now, pulled)
            self._release(self.d2h, host, now)
            self._release(self.h2d, dev, now)

    @staticmethod
    def _release(d: _Direction, fd: int | None, now: float) -> None:
        while d.queue and d.queue[0][0] <= now:
            _, frame = d.queue.popleft()
            if fd is None:
                continue  # unplugged: the bytes go nowhere
            try:
                n = os.write(fd, frame)
            except (BlockingIOError, OSError):
                n = 0
            if n < len(frame):
                d.stats.overflow_bytes += len(frame) - n


class RemoteWire:
    """The view of a ``FaultyWire`` that runs in the simulated firmware's process (``FirmwareProcess``):
    the same counts (``h2d.stats``, ``d2h.stats``), ``pull_log``, ``summary()`` and ``pull_now()``, each asked
    of that process."""

    def __init__(self, firmware: object) -> None:
        self._fw = firmware

    def _report(self) -> dict[str, object]:
        rep = self._fw.wire_report()  # type: ignore[attr-defined]
        return rep or {"h2d": {}, "d2h": {}, "pull_log": [], "summary": ""}

    @property
    def h2d(self) -> object:
        from types import SimpleNamespace

        return SimpleNamespace(name="h2d", stats=DirectionStats(**self._report()["h2d"]))  # type: ignore[arg-type]

    @property
    def d2h(self) -> object:
        from types import SimpleNamespace

        return SimpleNamespace(name="d2h", stats=DirectionStats(**self._report()["d2h"]))  # type: ignore[arg-type]

    @property
    def pull_log(self) -> list[tuple[float, float]]:
        return [tuple(p) for p in self._report()["pull_log"]]  # type: ignore[attr-defined]

    def summary(self) -> str:
        return str(self._report()["summary"])

    def pull_now(self, duration_s: float, after_s: float = 0.0) -> None:
        self._fw.pull(duration_s, after_s)  # type: ignore[attr-defined]


def _read(fd: int) -> bytes:
    try:
        return os.read(fd, 65536)
    except BlockingIOError:
        return b""
    except OSError as exc:
        if exc.errno not in (errno.EIO, errno.EBADF):
            log.debug("faulty wire: read error %s", exc)
        return b""
