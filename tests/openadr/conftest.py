"""A loopback router, openleadr's own `OpenADRServer` (the lab VTN) and the VEN on threads, and what reaches the
site's reference key."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import pytest

from common.model.config import Config
from common.model.openadr import OpenADRConfig
from common.wire.bus import BusConfig, Keys, free_port, open_session, router_config
from common.wire.messages import ReferenceSchedule, decode
from services.openadr_ven.service import VenOptions, run_openadr_ven
from services.openadr_ven.vtn import LabVtn, VtnThread

SITE = "oadr"
STEP = 600.0


@dataclass
class Ven:
    """A VEN on a thread: `refs` is every schedule published on the reference key (receipt monotonic, message)."""

    bus: BusConfig
    refs: list[tuple[float, ReferenceSchedule]] = field(default_factory=list)
    result: dict = field(default_factory=dict)
    lines: list[str] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None

    def start(self, url: str, cfg: OpenADRConfig, now: Callable[[], float] = time.time, config: Config | None = None,
              name: str = SITE) -> Ven:
        """Run the VEN of `config` (default: the defaults) with `cfg` as its `[openadr]` section."""
        self.result.clear()
        config = (config or Config()).model_copy(update={"openadr": cfg})

        def body() -> None:
            self.result.update(run_openadr_ven(config, self.bus, VenOptions(
                vtn_url=url, ven_name=name, check_s=0.1, stop=self.stop), now=now, log=self.lines.append))

        self.thread = threading.Thread(target=body, daemon=True)
        self.thread.start()
        return self

    def wait(self, pred: Callable[[], bool], timeout: float = 10.0, what: str = "") -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}; VEN log: {self.lines[-8:]}")
            time.sleep(0.05)

    def finish(self) -> dict:
        self.stop.set()
        assert self.thread is not None
        self.thread.join(15)
        assert not self.thread.is_alive(), "the VEN did not stop"
        return self.result


@pytest.fixture
def bus() -> Iterator[BusConfig]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(router_config(ep)):
        yield BusConfig(connect=(ep,), site=SITE)


@pytest.fixture
def ven(bus: BusConfig) -> Iterator[Ven]:
    v = Ven(bus)
    with open_session(bus) as session:
        sub = session.declare_subscriber(Keys(SITE).reference, lambda s: v.refs.append(
            (time.monotonic(), decode(s.payload.to_bytes(), ReferenceSchedule))))
        try:
            yield v
        finally:
            if v.thread is not None and v.thread.is_alive():
                v.finish()
            sub.undeclare()


@contextlib.contextmanager
def lab_vtn(**kw) -> Iterator[VtnThread]:
    vt = VtnThread(LabVtn(port=kw.pop("port", None) or free_port(), **kw)).start()
    try:
        yield vt
    finally:
        with contextlib.suppress(Exception):
            vt.stop()


def grid_now() -> float:
    """The start of the current simulation step (the site's grid)."""
    epoch = Config().time.calendar().epoch_s
    return epoch + (time.time() - epoch) // STEP * STEP
