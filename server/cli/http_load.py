"""A small closed-loop HTTP/1.1 load generator for ``hrt1 bench console``, run as its own process
(``python -m server.cli.http_load URL SECONDS CLIENTS PATH...``) so that the clients' work does
not share the console's interpreter: each client keeps one keep-alive connection and sends its
next GET as soon as the last answer is read (no think time). Prints JSON: path -> latencies [ms],
and "errors": the non-200 answers (status line and path)."""
from __future__ import annotations

import asyncio
import json
import sys
import time
from urllib.parse import urlsplit


async def _client(host: str, port: int, paths: list[str], first: int, stop: float, lat: dict, errors: list,
                  headers: str) -> None:
    reader, writer = await asyncio.open_connection(host, port)
    i = first
    try:
        while time.monotonic() < stop:
            path = paths[i % len(paths)]
            i += 1
            t0 = time.perf_counter()
            writer.write(f"GET {path} HTTP/1.1\r\nHost: {host}\r\n{headers}\r\n".encode())
            await writer.drain()
            head = await reader.readuntil(b"\r\n\r\n")
            length = 0
            for line in head.split(b"\r\n")[1:]:
                k, _, v = line.partition(b":")
                if k.strip().lower() == b"content-length":
                    length = int(v)
            await reader.readexactly(length)
            ms = (time.perf_counter() - t0) * 1000.0
            if head.startswith(b"HTTP/1.1 200"):
                lat[path].append(ms)
            else:
                status = head.split(b"\r\n", 1)[0].decode(errors="replace")
                errors.append(f"{status} {path}")
    finally:
        writer.close()


async def run(url: str, seconds: float, clients: int, paths: list[str], token: str = "") -> dict:
    u = urlsplit(url)
    lat: dict[str, list[float]] = {p: [] for p in paths}
    errors: list[str] = []
    headers = f"Authorization: Bearer {token}\r\n" if token else ""
    stop = time.monotonic() + seconds
    await asyncio.gather(*(_client(u.hostname, u.port, paths, k, stop, lat, errors, headers)
                           for k in range(clients)))
    return {"latency_ms": lat, "errors": errors[:20], "error_count": len(errors)}


def main(argv: list[str] | None = None) -> None:
    a = sys.argv[1:] if argv is None else argv
    url, seconds, clients, paths = a[0], min(float(a[1]), 120.0), int(a[2]), a[3:]
    print(json.dumps(asyncio.run(run(url, seconds, clients, paths))))


if __name__ == "__main__":
    main()
