"""The bus: the one module that talks to zenoh.

Key layout (one site = one prefix, so two sites or two test runs never mix):

    pf/<site>/sensor/<id>/scan          scans from a driver or replayer
    pf/<site>/sensor/<id>/odom          odometry of a mobile sensor
    pf/<site>/sensor/<id>/foreground    foreground points of each scan
    pf/<site>/sensor/<id>/background    background model
    pf/<site>/detections                people of each fused frame
    pf/<site>/tracks                    confirmed tracks of each fused frame
    pf/<site>/events/<event>            enter / exit / walk / stop
    pf/<site>/calibration               poses and clock offsets (time-sync)
    pf/<site>/status/<service>          heartbeat and counters
    pf/<site>/flow/<service>            --fast replay acknowledgements
    pf/<site>/end/<source>              end of a stream
    pf/<site>/alive/<service>           liveliness token of each running service

zenoh-python calls subscribers on its own threads; `Subscription` hands samples
to the asyncio loop in batches (one `call_soon_threadsafe` per wake-up, not per
sample). Publishers choose QoS on purpose: `reliable=True` (replay, recording,
events) blocks the publisher rather than drop; `reliable=False` (live sensor
paths) drops under congestion to keep latency low.

Reliable is end to end, not only hop by hop: zenoh's reliability stops at each
link (a link closed under load, or a transport re-opened, loses what was in
flight, and zenoh says so itself), so reliable publishers are zenoh-ext
`AdvancedPublisher`s that keep their last CACHE_SAMPLES samples and announce
their sequence numbers (periodic heartbeat), and every subscriber is an
`AdvancedSubscriber` that notices a gap and fetches the missing samples from
that cache, delivering in order. What cannot be recovered is counted in
`Subscription.missed`. Best-effort publishers stay plain (nothing to recover).
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import threading
from collections import deque
from collections.abc import AsyncIterator, Iterable
from dataclasses import dataclass, field
from typing import Any

import msgspec
import zenoh
import zenoh.ext as zext

from . import messages
from .config import BusConfig, Site

PREFIX = "pf"
ENV_ENDPOINT = "PEOPLEFLOW_BUS"  # overrides the site's [bus] endpoint (tests, several runs on one host)
# A reliable publisher's recovery cache: twice the --fast flow window (base.FLOW_WINDOW
# messages in flight, so at most as many samples), and about 40 s of a 25 Hz live stream.
CACHE_SAMPLES = 1024
HEARTBEAT_S = 0.1  # periodic heartbeat: a subscriber notices a lost last sample, and retries a failed recovery
# A blocked reliable link is closed after this long (zenoh's default is 5 s, which a
# loaded 2-core host can reach; the recovery cache covers a close, but not closing is better).
BLOCK_BEFORE_CLOSE_US = 60_000_000


def site_prefix(site: str) -> str:
    return f"{PREFIX}/{site}"


class Keys:
    """Bus keys of one site."""

    def __init__(self, site: str):
        self.site = site
        self.root = site_prefix(site)

    def scan(self, sensor: str) -> str:
        return f"{self.root}/sensor/{sensor}/scan"

    def odom(self, sensor: str) -> str:
        return f"{self.root}/sensor/{sensor}/odom"

    def foreground(self, sensor: str) -> str:
        return f"{self.root}/sensor/{sensor}/foreground"

    def background(self, sensor: str) -> str:
        return f"{self.root}/sensor/{sensor}/background"

    @property
    def detections(self) -> str:
        return f"{self.root}/detections"

    @property
    def tracks(self) -> str:
        return f"{self.root}/tracks"

    def events(self, event: str = "*") -> str:
        return f"{self.root}/events/{event}"

    @property
    def calibration(self) -> str:
        return f"{self.root}/calibration"

    def status(self, service: str = "*") -> str:
        return f"{self.root}/status/{service}"

    def flow(self, service: str = "*") -> str:
        return f"{self.root}/flow/{service}"

    def end(self, source: str = "*") -> str:
        return f"{self.root}/end/{source}"

    def alive(self, service: str = "*") -> str:
        return f"{self.root}/alive/{service}"

    def of(self, msg: dict[str, Any]) -> str:
        """The key a message of its kind is published on (the layout above)."""
        kind = msg["kind"]
        if kind in ("scan", "odometry", "foreground", "background"):
            part = {"scan": "scan", "odometry": "odom", "foreground": "foreground", "background": "background"}[kind]
            return f"{self.root}/sensor/{msg['sensor']}/{part}"
        if kind == "event":
            return self.events(msg["event"])
        if kind in ("status", "flow"):
            return f"{self.root}/{kind}/{msg['service']}"
        if kind == "end":
            return self.end(msg["source"])
        return f"{self.root}/{kind}"

    @property
    def everything(self) -> str:
        return f"{self.root}/**"


def free_loopback_endpoint() -> str:
    """A free TCP port on loopback, as a zenoh endpoint (demo and tests: one bus per run)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def endpoint_for(bus: BusConfig) -> str:
    return os.environ.get(ENV_ENDPOINT) or bus.endpoint


def zenoh_config(bus: BusConfig, listen: bool = False) -> zenoh.Config:
    """The zenoh config for one process: from the site's [bus], never hard-coded elsewhere.

    The supervisor (`listen=True`) listens on the site endpoint; every service
    connects to it and listens on a free loopback port of its own, so that
    gossip lets peers reach each other directly.
    """
    conf = zenoh.Config.from_file(str(bus.config_file)) if bus.config_file else zenoh.Config()
    endpoint = endpoint_for(bus)
    conf.insert_json5("mode", json.dumps(bus.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bus.multicast_scouting))
    if not bus.config_file:
        conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                          json.dumps(BLOCK_BEFORE_CLOSE_US))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([endpoint, *bus.listen]))
        conf.insert_json5("connect/endpoints", json.dumps(list(bus.connect)))
    else:
        own = list(bus.listen) or (["tcp/127.0.0.1:0"] if bus.mode == "peer" else [])
        conf.insert_json5("listen/endpoints", json.dumps(own))
        conf.insert_json5("connect/endpoints", json.dumps([endpoint, *bus.connect]))
        # Wait for the supervisor's endpoint rather than fail: services may start first.
        conf.insert_json5("connect/timeout_ms", json.dumps({"router": -1, "peer": -1, "client": -1}))
        conf.insert_json5("connect/exit_on_failure", json.dumps({"router": False, "peer": False, "client": False}))
    return conf


_log_ready = False


def _init_zenoh_log() -> None:
    """zenoh's own log (links, sessions) when RUST_LOG asks for it, e.g. RUST_LOG=zenoh=warn.
    Off by default: zenoh logs to stdout, where commands such as `events` print their output."""
    global _log_ready
    if not _log_ready and os.environ.get("RUST_LOG"):
        _log_ready = True
        zenoh.init_log_from_env_or("error")


class Subscription:
    """Samples of one key expression, delivered to asyncio in arrival order.

    Iterate with `async for key, payload in sub` (payload is bytes), or use
    `messages()` to get decoded, validated dicts; a message that fails is
    counted in `bad` and reported through `on_bad`, never raised.
    """

    def __init__(self, session: zenoh.Session, key: str, loop: asyncio.AbstractEventLoop,
                 max_pending: int | None = None, history: int = 0, recover: bool = True):
        self.key = key
        self._loop = loop
        # Live paths bound the backlog and drop the oldest samples (counted in `dropped`);
        # replay paths leave it unbounded: their producers are held back by flow control.
        self._buf: deque[tuple[str, bytes]] = deque(maxlen=max_pending)
        self.dropped = 0
        self._event = asyncio.Event()
        self._pending = False
        self._closed = False
        self.received = 0  # messages (a batch sample holds several)
        self.samples = 0  # zenoh samples
        self.bad = 0
        self.missed = 0  # samples of reliable publishers lost and not recovered
        # history: also the last `history` samples each reliable publisher of the key still holds
        # in its cache, late publishers included (a monitor sees a status sent long ago at once).
        # recover=False: a monitor that only samples a stream does not fetch what it missed.
        extra: dict[str, Any] = {}
        if history:
            extra["history"] = zext.HistoryConfig(detect_late_publishers=True, max_samples=history)
        if recover:
            extra["recovery"] = zext.RecoveryConfig(heartbeat=True)
        self._sub = zext.declare_advanced_subscriber(session, key, self._on_sample, subscriber_detection=True, **extra)
        self._misses = self._sub.sample_miss_listener(self._on_miss)

    def _on_miss(self, miss: zext.Miss) -> None:  # zenoh thread
        self.missed += miss.nb

    def _on_sample(self, sample: zenoh.Sample) -> None:  # zenoh thread
        self.samples += 1
        if self._buf.maxlen is not None and len(self._buf) == self._buf.maxlen:
            self.dropped += 1
        self._buf.append((str(sample.key_expr), sample.payload.to_bytes()))
        if not self._pending:
            self._pending = True
            try:
                self._loop.call_soon_threadsafe(self._event.set)
            except RuntimeError:  # loop closed during shutdown
                pass

    def pending(self) -> int:
        return len(self._buf)

    def drain_nowait(self) -> list[tuple[str, bytes]]:
        out = []
        buf = self._buf
        while buf:
            key, payload = buf.popleft()
            batch = unpack_batch(payload)
            if batch is None:
                out.append((key, payload))
            else:
                out.extend((key, p) for p in batch)
        self.received += len(out)
        return out

    async def batches(self) -> AsyncIterator[list[tuple[str, bytes]]]:
        while not self._closed:
            if self._buf:
                yield self.drain_nowait()
                continue
            self._pending = False
            if self._buf:
                continue
            await self._event.wait()
            self._event.clear()

    async def __aiter__(self) -> AsyncIterator[tuple[str, bytes]]:
        async for batch in self.batches():
            for item in batch:
                yield item

    async def messages(self, on_bad=None) -> AsyncIterator[tuple[str, dict[str, Any]]]:
        async for key, payload in self:
            try:
                yield key, messages.decode(payload)
            except messages.MessageError as e:
                self.bad += 1
                if on_bad:
                    on_bad(key, e)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._event.set()
            for handle in (self._misses, self._sub):
                try:
                    handle.undeclare()
                except zenoh.ZError:
                    pass


# Batches (--fast): what a publisher puts in one turn of the event loop goes out as one
# zenoh sample, a msgpack array of the encoded messages (a message itself is a msgpack
# map, so the first byte tells them apart); subscribers hand the messages on one by one.
# Per-sample costs (zenoh's put, its callback thread, the GIL hand-over) were most of the
# bus's share of a --fast run.
BATCH_BYTES = 64 * 1024  # zenoh's own batch size: a fuller batch goes out at once
BATCH_MESSAGES = 256
_BATCH_ENCODER = msgspec.msgpack.Encoder()
_BATCH_DECODER = msgspec.msgpack.Decoder(list[bytes])  # typed: a payload of anything else is no batch
_ARRAY_FIRST_BYTES = frozenset([*range(0x90, 0xA0), 0xDC, 0xDD])


def pack_batch(payloads: list[bytes]) -> bytes:
    return _BATCH_ENCODER.encode(payloads)


def unpack_batch(payload: bytes) -> list[bytes] | None:
    """The messages of a batch sample; None when the payload is not a batch."""
    if not payload or payload[0] not in _ARRAY_FIRST_BYTES:
        return None
    try:
        return _BATCH_DECODER.decode(payload)
    except msgspec.DecodeError:  # not an array of bins: a bad message, the consumer reports it
        return None


@dataclass
class Publisher:
    key: str
    _pub: Any
    check: bool = True
    batch: bool = False
    _pending: list[bytes] = field(default_factory=list)
    _pending_bytes: int = 0

    def put(self, msg: dict[str, Any]) -> None:
        self.put_bytes(messages.encode(msg, check=self.check))

    def put_bytes(self, payload: bytes) -> None:
        if not self.batch:
            self._pub.put(payload)
            return
        if not self._pending:
            asyncio.get_running_loop().call_soon(self.flush)
        self._pending.append(payload)
        self._pending_bytes += len(payload)
        if self._pending_bytes >= BATCH_BYTES or len(self._pending) >= BATCH_MESSAGES:
            self.flush()

    def flush(self) -> None:
        """Send what is batched now (also called by the event loop after the turn that put it)."""
        pending = self._pending
        if not pending:
            return
        self._pending, self._pending_bytes = [], 0
        self._pub.put(pending[0] if len(pending) == 1 else pack_batch(pending))

    def close(self) -> None:
        try:
            self.flush()
            self._pub.undeclare()
        except zenoh.ZError:
            pass


class Bus:
    """One zenoh session of one process, with the site's key layout.

    Use as `async with Bus(site, "fusion") as bus:`. Closing undeclares
    everything and closes the session; it never blocks forever.
    """

    def __init__(self, site: Site, service: str, listen: bool = False):
        self.site = site
        self.service = service
        self.keys = Keys(site.name)
        self._listen = listen
        self.session: zenoh.Session | None = None
        self._subs: list[Subscription] = []
        self._pubs: list[Publisher] = []
        self._token = None
        self._loop: asyncio.AbstractEventLoop | None = None

    async def __aenter__(self) -> Bus:
        self.open()
        return self

    async def __aexit__(self, *exc) -> None:
        self.close()

    def open(self) -> Bus:
        self._loop = asyncio.get_running_loop()
        _init_zenoh_log()
        self.session = zenoh.open(zenoh_config(self.site.bus, listen=self._listen))
        return self

    def publisher(self, key: str, reliable: bool = True, express: bool = False, check: bool = True,
                  batch: bool = False) -> Publisher:
        """`batch=True` (--fast data streams) sends what one loop turn puts as one sample (see BATCH_BYTES)."""
        assert self.session is not None
        if reliable:
            pub = zext.declare_advanced_publisher(
                self.session, key, express=express,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                priority=zenoh.Priority.DATA,
                cache=zext.CacheConfig(CACHE_SAMPLES),
                sample_miss_detection=zext.MissDetectionConfig(heartbeat=HEARTBEAT_S),
                publisher_detection=True,
            )
        else:
            pub = self.session.declare_publisher(
                key, express=express,
                congestion_control=zenoh.CongestionControl.DROP,
                reliability=zenoh.Reliability.BEST_EFFORT,
                priority=zenoh.Priority.DATA_HIGH,
            )
        publisher = Publisher(key, pub, check, batch)
        self._pubs.append(publisher)
        return publisher

    def subscribe(self, key: str, max_pending: int | None = None, history: int = 0,
                  recover: bool = True) -> Subscription:
        """Subscribe to a key expression; `max_pending` bounds the backlog of a live path (oldest dropped);
        `history` > 0 first delivers up to that many of the latest samples of each reliable publisher;
        `recover=False` leaves lost samples lost (a monitor sampling a stream, not consuming it)."""
        assert self.session is not None and self._loop is not None
        sub = Subscription(self.session, key, self._loop, max_pending, history, recover)
        self._subs.append(sub)
        return sub

    def flush(self) -> None:
        """Send every batch still held (before a message that must not overtake them)."""
        for p in self._pubs:
            p.flush()

    def missed(self) -> int:
        """Samples of reliable publishers this process lost for good (see Subscription.missed)."""
        return sum(s.missed for s in self._subs)

    def dropped(self) -> int:
        """Samples the bounded (live) subscriptions of this process dropped, oldest first."""
        return sum(s.dropped for s in self._subs)

    def announce(self) -> None:
        """Declare this service alive. Call after its subscribers are declared."""
        assert self.session is not None
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.service))

    def alive_services(self, timeout: float = 1.0) -> set[str]:
        assert self.session is not None
        names = set()
        for reply in self.session.liveliness().get(self.keys.alive("*"), timeout=timeout):
            if reply.ok is not None:
                names.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return names

    async def wait_for_services(self, names: Iterable[str], timeout: float = 30.0) -> set[str]:
        """Wait until every named service has announced itself; returns the missing ones."""
        want = set(names)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            up = await asyncio.to_thread(self.alive_services, 0.5)
            missing = want - up
            if not missing or loop.time() > deadline:
                return missing
            await asyncio.sleep(0.05)

    def close(self) -> None:
        # Undeclare first: a session closed (or a process exiting) with advanced
        # publishers or subscribers still declared can hang.
        for s in self._subs:
            s.close()
        self._subs.clear()
        for p in self._pubs:
            p.close()
        self._pubs.clear()
        if self._token is not None:
            try:
                self._token.undeclare()
            except zenoh.ZError:
                pass
            self._token = None
        if self.session is not None:
            session, self.session = self.session, None
            # zenoh's close can wait on in-flight work; never let it hang a shutdown.
            t = threading.Thread(target=session.close, daemon=True)
            t.start()
            t.join(timeout=3.0)
