"""A hostile or broken publisher, for robustness tests and the soak: garbage at every key of a site.

`Sprayer` joins the bus as an ordinary client, listens to everything under `evfleet/<site>/**` and
answers real traffic with damage, at `ratio` damaged messages per real one, on the same keys:

- bytes that are not msgpack, msgpack that is not a map, a map of another schema version;
- a real message with a field out of range (SOC 1.5, negative power or energy, a negative
  departure), an unknown field added, a required field removed, a column of the wrong length;
- a real message replayed as it was (a duplicate) or with an older `seq` (out of order);
- now and then a flood: `flood` samples of garbage on one key at once.

It never forges a *valid* new message: telling a forged valid message from a real one is the
router's access control (docs/security.md), not the receivers' checks. Everything it sends must
be rejected, so a run under spray must equal the clean run.
"""

from __future__ import annotations

import queue
import random
import threading
import time
from dataclasses import dataclass, field

import msgpack
import zenoh

from common.wire.bus import BusConfig

KINDS = ("bytes", "not_a_map", "version", "out_of_range", "unknown_field", "missing_field", "duplicate",
         "out_of_order", "columns")


@dataclass
class SprayStats:
    """What the sprayer did. How much of it happens before a run ends depends on timing (it answers
    real messages from a thread of its own); the accounting does not: every real message seen is
    answered (`answered`, at `ratio`) or not, and every answer is sent, still queued when the sprayer
    stopped (`unsent`) or dropped for a full queue (`dropped`)."""

    seen: int = 0  # real messages observed
    answered: int = 0  # real messages taken to be answered with damage (ratio)
    sent: int = 0  # damaged messages published (answers and floods)
    flooded: int = 0  # of `sent`, flood samples
    unsent: int = 0  # answered, but still queued when stopped (the run had ended)
    dropped: int = 0  # answered, but the queue was full
    by_kind: dict[str, int] = field(default_factory=dict)
    by_key: dict[str, int] = field(default_factory=dict)  # damaged messages published per key

    @property
    def replies(self) -> int:
        """Answers published (sent without the floods)."""
        return self.sent - self.flooded


def damage(rng: random.Random, payload: bytes, kind: str) -> bytes | None:
    """One damaged variant of a real payload, or None when `kind` does not apply to it."""
    if kind == "bytes":
        return rng.randbytes(rng.randint(0, 48))
    if kind == "not_a_map":
        return msgpack.packb(rng.choice([[1, 2, 3], "status", 42, None, 3.5]))
    try:
        raw = msgpack.unpackb(payload, raw=False)
    except Exception:
        return None
    if not isinstance(raw, dict):
        return None
    raw = dict(raw)
    if kind == "version":
        raw["v"] = rng.choice([0, 2, 99, "1"])
    elif kind == "out_of_range":
        choices = [k for k in ("soc", "power_kw", "energy_needed_kwh", "energy_to_full_kwh", "departure",
                               "max_power_kw", "valid_until", "step") if k in raw and not isinstance(raw[k], bytes)]
        if not choices:
            return None
        k = rng.choice(choices)
        if k == "soc":
            raw[k] = rng.choice([1.5, -0.2])
        elif k == "valid_until":
            raw[k] = raw["time"] - 3600.0  # expired when sent
        elif k == "departure":
            if raw[k] is None:
                return None
            raw[k] = -1.0  # a departure in the past is a driver staying on (valid); before the epoch is not
        else:
            raw[k] = -1
    elif kind == "unknown_field":
        raw["surprise"] = 1
    elif kind == "missing_field":
        raw.pop(rng.choice([k for k in raw if k != "v"]), None)
    elif kind == "duplicate":
        return payload
    elif kind == "out_of_order":
        if raw.get("seq", 0) <= 0:
            return None
        raw["seq"] -= 1
    elif kind == "columns":
        cols = [k for k, v in raw.items() if isinstance(v, bytes)]
        if not cols:
            return None
        raw[rng.choice(cols)] = rng.randbytes(7)  # not a whole number of float64
    return msgpack.packb(raw, use_bin_type=True)


class Sprayer:
    """Damage at `ratio` messages per real one on a site's keys, from a thread of its own session."""

    def __init__(self, bus: BusConfig, ratio: float = 1.0, flood: int = 0, flood_every: int = 2000,
                 seed: int = 0, kinds: tuple[str, ...] = KINDS) -> None:
        self.bus, self.ratio, self.flood, self.flood_every = bus, ratio, flood, flood_every
        self.kinds = kinds
        self.rng = random.Random(seed)
        self.stats = SprayStats()
        self._q: queue.Queue[tuple[str, bytes] | None] = queue.Queue(maxsize=100_000)
        self._credit = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sprayer", daemon=True)
        self._ready = threading.Event()
        self.error: BaseException | None = None

    def start(self, timeout_s: float = 30.0) -> Sprayer:
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError(f"sprayer: no session in {timeout_s:g} s: {self.error!r}")
        return self

    def stop(self) -> SprayStats:
        self._stop.set()
        self._q.put(None)
        self._thread.join(30)
        while True:  # what is left was answered but never sent
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                break
            self.stats.unsent += item is not None
        return self.stats

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.stats.seen += 1
        self._credit += self.ratio
        if self._credit >= 1.0:
            self._credit -= 1.0
            self.stats.answered += 1
            try:
                self._q.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
            except queue.Full:
                self.stats.dropped += 1

    def _count(self, key: str, kind: str, n: int) -> None:
        st = self.stats
        st.sent += n
        st.by_kind[kind] = st.by_kind.get(kind, 0) + n
        st.by_key[key] = st.by_key.get(key, 0) + n

    def _run(self) -> None:
        base = f"evfleet/{self.bus.site}/**"
        deadline = time.monotonic() + 30
        session = None
        while session is None:
            try:
                session = zenoh.open(self.bus.model_copy(update={"connect_timeout_ms": 1000}).zenoh_config())
            except Exception as exc:  # the router may not be up yet
                self.error = exc
                if time.monotonic() > deadline:
                    return
                time.sleep(0.1)
        try:
            sub = session.declare_subscriber(base, self._on_sample, allowed_origin=zenoh.Locality.REMOTE)
            self._ready.set()
            n = 0
            while not self._stop.is_set():
                item = self._q.get()
                if item is None:
                    break
                key, payload = item
                kind = self.rng.choice(self.kinds)
                bad = damage(self.rng, payload, kind)
                if bad is None:
                    kind, bad = "bytes", damage(self.rng, payload, "bytes")
                session.put(key, bad)
                self._count(key, kind, 1)
                n += 1
                if self.flood and n % self.flood_every == 0:
                    for _ in range(self.flood):
                        session.put(key, b"\xc1")
                    self._count(key, "flood", self.flood)
                    self.stats.flooded += self.flood
            sub.undeclare()
        finally:
            session.close()
