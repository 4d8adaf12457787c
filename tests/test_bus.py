"""The bus between real processes: zenoh on loopback, one endpoint and site name per test."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

import pytest

from busutil import free_port, isolated_env, memory_site, python, unique_site_name
from message_examples import examples
from peopleflow import messages
from peopleflow.bus import Bus, Keys

HERE = Path(__file__).resolve().parent


@pytest.fixture
def bus_env(monkeypatch):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    monkeypatch.setenv("PEOPLEFLOW_BUS", endpoint)
    return endpoint


async def test_two_processes_exchange_every_message_kind(bus_env):
    name = unique_site_name("bus")
    site = memory_site(name)
    async with Bus(site, "test", listen=True) as bus:
        echoes = bus.subscribe(f"{bus.keys.root}/echo/**")
        peer = python(str(HERE / "echo_peer.py"), name, env=isolated_env(bus_env))
        try:
            assert not await bus.wait_for_services(["echo"], timeout=20), "echo peer never came up"
            sent = {}
            for msg in examples().values():
                key = bus.keys.of(msg)
                bus.publisher(key).put(msg)
                sent[key[len(bus.keys.root) + 1:]] = msg
            got = {}
            async with asyncio.timeout(20):
                async for key, msg in echoes.messages():
                    got[key[len(bus.keys.root) + len("/echo/"):]] = msg
                    if len(got) == len(sent):
                        break
            assert got == sent
            assert {m["kind"] for m in got.values()} == set(messages.kinds())
        finally:
            peer.kill()
            peer.wait()


async def test_bad_payload_is_counted_not_fatal(bus_env):
    site = memory_site()
    async with Bus(site, "test", listen=True) as bus:
        sub = bus.subscribe(bus.keys.tracks)
        pub = bus.publisher(bus.keys.tracks)
        bad = []
        await asyncio.sleep(0.2)
        pub.put_bytes(b"\x00not msgpack at all")
        pub.put(examples()["tracks"])
        async with asyncio.timeout(10):
            async for _key, msg in sub.messages(on_bad=lambda k, e: bad.append((k, str(e)))):
                assert msg["kind"] == "tracks"
                break
        assert sub.bad == 1 and bad and bad[0][0] == bus.keys.tracks


async def test_reliable_publisher_delivers_a_burst_complete_and_in_order(bus_env):
    """Replay QoS: a burst far larger than any queue arrives whole, in order, across processes."""
    name = unique_site_name("burst")
    site = memory_site(name)
    n = 5000
    async with Bus(site, "test", listen=True) as bus:
        echoes = bus.subscribe(f"{bus.keys.root}/echo/**")
        peer = python(str(HERE / "echo_peer.py"), name, env=isolated_env(bus_env))
        try:
            assert not await bus.wait_for_services(["echo"], timeout=20)
            pub = bus.publisher(bus.keys.scan("s0"))
            base = examples()["scan"]
            for i in range(n):
                pub.put({**base, "seq": i})
            seqs = []
            async with asyncio.timeout(60):
                async for _key, msg in echoes.messages():
                    seqs.append(msg["seq"])
                    if len(seqs) == n:
                        break
            assert seqs == list(range(n))
        finally:
            peer.kill()
            peer.wait()


async def test_liveliness_shows_who_is_up(bus_env):
    site = memory_site()
    async with Bus(site, "test", listen=True) as bus:
        bus.announce()
        assert "test" in await asyncio.to_thread(bus.alive_services, 1.0)
        assert await bus.wait_for_services(["nobody"], timeout=0.5) == {"nobody"}


class LinkCutter:
    """A TCP relay on loopback in front of a zenoh endpoint. `cut()` aborts every connection
    through it, as a link closed under load does: what was in flight is lost, and zenoh
    opens a new session on its own."""

    def __init__(self, target_port: int):
        self.target_port = target_port
        self.port = free_port()
        self._writers: list[asyncio.StreamWriter] = []
        self._server: asyncio.AbstractServer | None = None

    async def __aenter__(self) -> LinkCutter:
        self._server = await asyncio.start_server(self._relay, "127.0.0.1", self.port)
        return self

    async def __aexit__(self, *exc) -> None:
        self.cut()
        assert self._server is not None
        self._server.close()

    async def _relay(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.target_port)
        self._writers += [writer, up_writer]

        async def pump(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
            with contextlib.suppress(ConnectionError, OSError):
                while data := await src.read(1 << 16):
                    dst.write(data)
                    await dst.drain()
            dst.transport.abort()

        await asyncio.gather(pump(reader, up_writer), pump(up_reader, writer))

    def cut(self) -> None:
        for w in self._writers:
            w.transport.abort()
        self._writers.clear()


async def test_reliable_stream_survives_a_cut_link(bus_env, monkeypatch):
    """Zenoh's reliability is per hop: when the link under a session is cut mid-stream, the
    samples in flight are fetched back from the publisher's cache, in order, once zenoh has
    reconnected; a best-effort stream on the same link loses them."""
    name = unique_site_name("cut")
    site = memory_site(name)
    keys = Keys(name)
    n, window, cut_at = 1500, 256, 500
    got: list[int] = []
    async with Bus(site, "sub", listen=True) as rx, LinkCutter(int(bus_env.rsplit(":", 1)[1])) as cutter:
        reliable_in = rx.subscribe(keys.scan("s0"))
        best_effort_in = rx.subscribe(keys.foreground("s0"))
        rx.announce()

        async def receive() -> None:
            async for _key, msg in reliable_in.messages():
                got.append(msg["seq"])
                if len(got) == n:
                    return

        # the publisher reaches the subscriber through the cutter only (no gossip of its own port)
        monkeypatch.setenv("PEOPLEFLOW_BUS", f"tcp/127.0.0.1:{cutter.port}")
        async with Bus(site, "pub") as tx:
            reliable_out = tx.publisher(keys.scan("s0"), reliable=True)
            best_effort_out = tx.publisher(keys.foreground("s0"), reliable=False)
            assert not await tx.wait_for_services(["sub"], timeout=20)
            await asyncio.sleep(0.5)
            receiver = asyncio.ensure_future(receive())
            scan = examples()["scan"]
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(60):
                    for seq in range(n):
                        while seq - len(got) > window:  # a --fast producer's flow window
                            await asyncio.sleep(0.005)
                        if seq == cut_at:
                            cutter.cut()
                        payload = messages.encode({**scan, "seq": seq})
                        reliable_out.put_bytes(payload)
                        best_effort_out.put_bytes(payload)
                        if seq % 20 == 0:
                            await asyncio.sleep(0.001)
                    await receiver
            receiver.cancel()
            await asyncio.sleep(0.5)
            lost_best_effort = n - len(best_effort_in.drain_nowait())
    assert got == list(range(n)), (f"every reliable sample arrives, once, in order: {len(got)} of {n}, "
                                   f"{reliable_in.missed} missed, last {got[-1:]}")
    assert reliable_in.missed == 0
    assert lost_best_effort > 0, "the cut lost nothing in flight: the test did not test"


async def test_batched_publisher_delivers_each_message_in_order(bus_env):
    """--fast publishers send one sample per loop turn; subscribers see the messages one by one,
    in order, and a bad payload among them is counted as before."""
    site = memory_site()
    async with Bus(site, "test", listen=True) as bus:
        sub = bus.subscribe(bus.keys.scan("s0"))
        pub = bus.publisher(bus.keys.scan("s0"), batch=True)
        await asyncio.sleep(0.3)
        scan = examples()["scan"]
        n = 3000
        for seq in range(n):
            pub.put({**scan, "seq": seq})
            if seq % 500 == 499:
                await asyncio.sleep(0)  # a loop turn: the batch goes out
        pub.put_bytes(b"\x93\x01\x02")  # a msgpack array that is not a batch: one bad message
        pub.put({**scan, "seq": n})
        bus.flush()
        got, bad = [], []
        async with asyncio.timeout(20):
            async for _key, msg in sub.messages(on_bad=lambda k, e: bad.append(k)):
                got.append(msg["seq"])
                if msg["seq"] == n:
                    break
    assert got == list(range(n + 1))
    assert len(bad) == 1
    assert sub.samples < n / 10, f"{sub.samples} samples for {n} messages: not batched"
