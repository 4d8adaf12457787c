"""A peer process for bus tests: echoes every message of a site back under pf/<site>/echo/<key>."""

from __future__ import annotations

import asyncio
import sys

from busutil import memory_site
from peopleflow.bus import Bus


async def main(site_name: str) -> None:
    site = memory_site(site_name)
    async with Bus(site, "echo") as bus:
        sub = bus.subscribe(bus.keys.everything)
        bus.announce()
        pubs = {}
        async for key, payload in sub:
            rel = key[len(bus.keys.root) + 1:]
            if rel.startswith(("echo/", "alive/")):
                continue
            if rel == "stop":
                return
            if rel not in pubs:
                pubs[rel] = bus.publisher(f"{bus.keys.root}/echo/{rel}")
            pubs[rel].put_bytes(payload)


if __name__ == "__main__":
    asyncio.run(main(sys.argv[1]))
