"""Does the dashboard disturb the loops? 50 Hz lateness with the dashboard closed vs open.

Runs the example cart (50 Hz control loop) in this process twice, on a fresh host each time:
  closed: no dashboard at all;
  open:   the dashboard serving, with pages streaming over WebSocket from a second process
          (and that process scraping /metrics once a second).
Prints the control loop's lateness p50/p99/max and overruns for both, side by side.

    .venv/bin/python bench/bench_dashboard.py                # 20 s each
    .venv/bin/python bench/bench_dashboard.py --duration 30 --pages 3
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def run_pages(url: str, pages: int) -> None:
    """The second process: keep ``pages`` WebSocket streams open until SIGTERM; print counts."""
    import aiohttp

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGTERM, stop.set)
        counts = {"messages": 0, "bytes": 0, "scrapes": 0}
        async with aiohttp.ClientSession() as session:
            sockets = [await session.ws_connect(url + "ws") for _ in range(pages)]

            async def read(socket: aiohttp.ClientWebSocketResponse) -> None:
                async for message in socket:
                    counts["messages"] += 1
                    counts["bytes"] += len(message.data)

            async def scrape() -> None:
                while not stop.is_set():
                    async with session.get(url + "metrics") as reply:
                        await reply.read()
                    counts["scrapes"] += 1
                    try:
                        await asyncio.wait_for(stop.wait(), 1.0)
                    except asyncio.TimeoutError:
                        pass

            readers = [loop.create_task(read(socket)) for socket in sockets]
            scraper = loop.create_task(scrape())
            print("connected", flush=True)
            await stop.wait()
            for task in [*readers, scraper]:
                task.cancel()
            await asyncio.gather(*readers, scraper, return_exceptions=True)
            for socket in sockets:
                await socket.close()
        print(json.dumps(counts), flush=True)

    asyncio.run(main())


def measure(duration_s: float, pages: int | None) -> dict[str, float | str]:
    """One phase on a fresh host; ``pages=None`` means no dashboard at all."""
    from carts.example import ExampleCart
    from ladder import CartHost
    from ladder.dashboard import start_dashboard

    host = CartHost(ExampleCart)
    server = client = None
    counts: dict[str, int] = {}
    try:
        if pages is not None:
            server = start_dashboard(host, ("127.0.0.1", 0))
            client = subprocess.Popen(
                [sys.executable, __file__, "--pages-process", server.url, "--pages", str(pages)],
                stdout=subprocess.PIPE, text=True,
            )
            assert client.stdout is not None
            if client.stdout.readline().strip() != "connected":
                raise RuntimeError("the page process did not connect")
        host.start()
        host.wait(duration_s)
        host.stop()
    finally:
        if client is not None:
            client.send_signal(signal.SIGTERM)
            output, _ = client.communicate(timeout=15)
            counts = json.loads(output.strip().splitlines()[-1])
        if server is not None:
            server.stop()
        host.stop()
    control = host.stats()["Control"]
    return {
        "phase": "closed" if pages is None else f"open, {pages} page(s)",
        "ticks": control.ticks,
        "p50": control.lateness.p50_ms,
        "p99": control.lateness.p99_ms,
        "max": control.lateness.max_ms,
        "op_p99": control.duration.p99_ms,
        "overruns": control.overruns,
        "messages": counts.get("messages", 0),
        "bytes_per_message": counts.get("bytes", 0) / max(1, counts.get("messages", 0)),
        "scrapes": counts.get("scrapes", 0),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per phase (default 20)")
    parser.add_argument("--pages", type=int, default=1, help="streaming pages in the open phase")
    parser.add_argument("--pages-process", metavar="URL", help=argparse.SUPPRESS)
    arguments = parser.parse_args()
    if arguments.pages_process:
        run_pages(arguments.pages_process, arguments.pages)
        return
    sys.setswitchinterval(0.0005)  # as the ladder command sets it
    print(f"example cart, Control loop every 20 ms, {arguments.duration:g} s per phase", flush=True)
    rows = [measure(arguments.duration, None), measure(arguments.duration, arguments.pages)]
    print(f"{'phase':<18}{'ticks':>7}{'late p50':>10}{'p99':>8}{'max ms':>8}{'op p99':>8}"
          f"{'overruns':>9}{'ws msgs':>9}{'B/msg':>7}{'scrapes':>8}")
    for row in rows:
        print(f"{row['phase']:<18}{row['ticks']:>7}{row['p50']:>10.3f}{row['p99']:>8.3f}{row['max']:>8.3f}"
              f"{row['op_p99']:>8.3f}{row['overruns']:>9}{row['messages']:>9}{row['bytes_per_message']:>7.0f}"
              f"{row['scrapes']:>8}")
    closed, opened = rows
    print(f"p99 lateness open - closed: {opened['p99'] - closed['p99']:+.3f} ms")


if __name__ == "__main__":
    main()
