"""Hostile clients against a running `anyd serve` (issue 11), driven by bench/hostile.sh.

Prints one line per attack: what the clients saw and the server's peak resident memory (VmHWM
from /proc/PID/status, which only grows, so each line's peak covers every attack before it).

    python bench/hostile.py --base http://127.0.0.1:PORT --pid PID [--header-timeout 2]
"""
import argparse
import asyncio
import base64
import json
import struct
import time
import zlib


def vm_hwm_mib(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


async def request(host, port, method, path, body=b"", headers=(), timeout=60.0):
    """One HTTP/1.1 request on a fresh connection; returns (status, seconds)."""
    started = time.monotonic()
    reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port), timeout)
    head = [f"{method} {path} HTTP/1.1", f"Host: {host}", "Connection: close"]
    head += list(headers)
    if body:
        head.append(f"Content-Length: {len(body)}")
    writer.write(("\r\n".join(head) + "\r\n\r\n").encode() + body)
    try:
        await writer.drain()
        line = await asyncio.wait_for(reader.readline(), timeout)
        await asyncio.wait_for(reader.read(), timeout)
    except (ConnectionError, asyncio.TimeoutError):
        line = b""
    writer.close()
    status = int(line.split()[1]) if len(line.split()) > 1 else 0
    return status, time.monotonic() - started


def tiny_png():
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    raw = b"".join(b"\x00" + b"\x00\x00\x00" * 4 for _ in range(4))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 4, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def big_bodies(size):
    point = b'{"lat":25.86,"lon":-80.2}'
    points = b"[" + b",".join([point] * (size // (len(point) + 1))) + b"]"
    frame = json.dumps({"image": base64.b64encode(tiny_png()).decode(), "speed": 3, "city": "MIA"}).encode()
    frames = b'{"frames":[' + b",".join([frame] * (size // (len(frame) + 1))) + b"]}"
    return points, frames


async def oversized_bodies(host, port, pid, n, size_mb):
    points, frames = big_bodies(size_mb << 20)
    json_type = ("Content-Type: application/json",)
    before = vm_hwm_mib(pid)
    started = time.monotonic()
    jobs = [request(host, port, "POST", "/v1/regions/lookup", points, json_type) for _ in range(n)]
    jobs += [request(host, port, "POST", "/v1/waypoints/batch", frames, json_type) for _ in range(n)]
    answers = await asyncio.gather(*jobs)
    statuses = {}
    for status, _ in answers:
        statuses[status] = statuses.get(status, 0) + 1
    print(f"oversized bodies: {2 * n} concurrent {size_mb} MB JSON bodies ({n} lookup, {n} batch): "
          f"statuses {statuses}, {time.monotonic() - started:.1f} s; "
          f"server peak RSS {before:.0f} -> {vm_hwm_mib(pid):.0f} MiB")


async def slow_connections(host, port, pid, n, header_timeout):
    """n connections that send half a request head and then one header byte a second."""
    closed_at = []
    started = time.monotonic()

    async def slowloris():
        try:
            reader, writer = await asyncio.open_connection(host, port)
        except OSError:
            closed_at.append(None)
            return
        writer.write(f"GET /healthz HTTP/1.1\r\nHost: {host}\r\n".encode())
        try:
            for i in range(int(header_timeout * 10) + 30):
                writer.write(b"X")
                await writer.drain()
                try:
                    if await asyncio.wait_for(reader.read(1), 1.0) == b"":
                        break
                except asyncio.TimeoutError:
                    continue
        except ConnectionError:
            pass
        closed_at.append(time.monotonic() - started)
        writer.close()

    attackers = [asyncio.create_task(slowloris()) for _ in range(n)]
    await asyncio.sleep(0.5)
    # Meanwhile an ordinary client keeps asking for health.
    latencies, failures = [], 0
    while not all(a.done() for a in attackers) and time.monotonic() - started < header_timeout + 30:
        status, seconds = await request(host, port, "GET", "/healthz", timeout=10)
        if status == 200:
            latencies.append(seconds)
        else:
            failures += 1
        await asyncio.sleep(0.1)
    await asyncio.gather(*attackers)
    closed = sorted(t for t in closed_at if t is not None)
    by_server = sum(1 for t in closed if t <= header_timeout + 5)
    latencies.sort()
    p50 = latencies[len(latencies) // 2] * 1e3 if latencies else float("nan")
    worst = latencies[-1] * 1e3 if latencies else float("nan")
    print(f"slow connections: {n} half-sent heads trickling a byte a second, header_read_timeout_s = "
          f"{header_timeout}: {by_server} closed by the server within the timeout + 5 s "
          f"(last after {closed[-1] if closed else float('nan'):.1f} s, {n - len(closed)} never connected); "
          f"meanwhile /healthz answered {len(latencies)} times (p50 {p50:.1f} ms, max {worst:.1f} ms), "
          f"{failures} failures; server peak RSS {vm_hwm_mib(pid):.0f} MiB")


async def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", required=True)
    p.add_argument("--pid", type=int, required=True)
    p.add_argument("--bodies", type=int, default=4, help="concurrent oversized bodies per route")
    p.add_argument("--body-mb", type=int, default=20)
    p.add_argument("--slow", type=int, default=1000, help="slow connections")
    p.add_argument("--header-timeout", type=float, default=2.0)
    a = p.parse_args()
    host, port = a.base.removeprefix("http://").rsplit(":", 1)
    print(f"server at rest: peak RSS {vm_hwm_mib(a.pid):.0f} MiB")
    await oversized_bodies(host, int(port), a.pid, a.bodies, a.body_mb)
    await slow_connections(host, int(port), a.pid, a.slow, a.header_timeout)


if __name__ == "__main__":
    asyncio.run(main())
