"""The bus between real processes: zenoh on loopback, one endpoint and site name per test."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from busutil import free_port, isolated_env, memory_site, python, unique_site_name
from message_examples import examples
from peopleflow import messages
from peopleflow.bus import Bus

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
