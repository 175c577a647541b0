"""Write floods: at most WRITES_PER_SECOND writes a second per connection and per token, then 429.

Seen before the limit: 1000 authenticated writes a second for 10 s pushed the Control loop's p99
lateness to 20-27 ms on a loaded machine (idle 0.6-2.7 ms), and 1000 a second with a wrong token
to 13 ms, each refused write a WARNING line. Refused writes count against the limit too (so a
token is not guessed faster), and their log lines fold.
"""

from __future__ import annotations

import http.client
import json
import logging
import subprocess
import sys
import time
from urllib.parse import urlsplit

import pytest

from ladder.dashboard import TOKEN_HEADER
from ladder.dashboard.server import WRITES_PER_SECOND, RateLimit

TOKEN = "test-token-5f1c"  # the dashboard fixtures' token


def test_a_bucket_takes_a_burst_of_its_rate_then_refills_at_it():
    limit = RateLimit(50)
    assert all(limit.allow("a", 0.0) for _ in range(50))
    assert not limit.allow("a", 0.0)
    assert limit.allow("b", 0.0), "each key has its own bucket"
    assert sum(limit.allow("a", 0.5) for _ in range(40)) == 25  # half a second: 25 more
    assert sum(limit.allow("a", 10.0) for _ in range(80)) == 50  # never more than a burst


def test_a_bucket_forgets_the_least_recently_used_keys():
    limit = RateLimit(2, max_keys=3)
    for key in "abcd":
        limit.allow(key, 0.0)
    assert list(limit._buckets) == ["b", "c", "d"]


def post(connection: http.client.HTTPConnection, token: str | None, value: float) -> int:
    headers = {"Content-Type": "application/json"}
    if token is not None:
        headers[TOKEN_HEADER] = token
    connection.request("POST", "/api/fields/v_cmd", body=json.dumps({"value": value}), headers=headers)
    reply = connection.getresponse()
    reply.read()
    return reply.status


def connect(server) -> http.client.HTTPConnection:
    address = urlsplit(server.url)
    return http.client.HTTPConnection(address.hostname, address.port, timeout=10)


@pytest.mark.timeout(60)
def test_a_connection_past_the_limit_gets_429_and_writes_nothing(stepped):
    host, server = stepped
    connection = connect(server)
    began = time.monotonic()
    statuses = [post(connection, TOKEN, 0.01 * number) for number in range(2 * WRITES_PER_SECOND)]
    elapsed = time.monotonic() - began
    written = statuses.count(200)
    assert set(statuses) <= {200, 429}, statuses
    assert WRITES_PER_SECOND <= written <= WRITES_PER_SECOND + elapsed * WRITES_PER_SECOND + 1, (written, elapsed)
    assert statuses[:WRITES_PER_SECOND] == [200] * WRITES_PER_SECOND, "the first burst is taken whole"
    last_written = max(number for number, status in enumerate(statuses) if status == 200)
    assert host.cart.v_cmd == pytest.approx(0.01 * last_written), "a refused write changed nothing"
    time.sleep(1.0)  # the bucket refills with time: a second passes
    assert post(connection, TOKEN, 0.5) == 200
    connection.close()


@pytest.mark.timeout(60)
def test_one_token_over_many_connections_is_limited_too(stepped):
    host, server = stepped
    began = time.monotonic()
    statuses = []
    for number in range(2 * WRITES_PER_SECOND):
        connection = connect(server)  # a new connection each time: only the token's bucket limits
        statuses.append(post(connection, TOKEN, 0.01))
        connection.close()
    elapsed = time.monotonic() - began
    assert statuses.count(200) <= WRITES_PER_SECOND + elapsed * WRITES_PER_SECOND + 1, statuses
    assert statuses.count(429) >= 1


@pytest.mark.timeout(60)
def test_guessed_tokens_are_limited_and_their_log_lines_fold(stepped, caplog):
    host, server = stepped
    began = time.monotonic()
    statuses = []
    with caplog.at_level(logging.DEBUG, logger="ladder.dashboard"):
        for number in range(3 * WRITES_PER_SECOND):
            connection = connect(server)  # new connections and a new token each time
            statuses.append(post(connection, f"guess-{number}", 1.0))
            connection.close()
    elapsed = time.monotonic() - began
    assert set(statuses) <= {403, 429}, statuses
    assert statuses.count(403) <= WRITES_PER_SECOND + elapsed * WRITES_PER_SECOND + 1, statuses
    assert host.cart.v_cmd == 0.0
    warnings = [record for record in caplog.records if record.levelno >= logging.WARNING]
    assert len(warnings) <= 3, [record.getMessage() for record in warnings]


FLOOD = """
import http.client, json, sys, time
host, port, token, seconds = sys.argv[1], int(sys.argv[2]), sys.argv[3], float(sys.argv[4])
connection = http.client.HTTPConnection(host, port, timeout=10)
statuses = {}
end = time.monotonic() + seconds
while time.monotonic() < end:
    connection.request("POST", "/api/fields/v_cmd", body=json.dumps({"value": 0.1}),
                       headers={"Content-Type": "application/json", "X-Ladder-Token": token})
    reply = connection.getresponse()
    reply.read()
    statuses[reply.status] = statuses.get(reply.status, 0) + 1
print(json.dumps(statuses))
"""


def control_lateness_p99_ms(host, seconds: float) -> tuple[float, int]:
    """The Control loop's p99 lateness over the next ``seconds`` (its recent window), and ticks run."""
    ticks_before = host.stats()["Control"].ticks
    time.sleep(seconds)  # the loop runs on its own threads meanwhile: this is the measuring window
    stats = host.stats()["Control"]
    return stats.lateness.p99_ms, stats.ticks - ticks_before


@pytest.mark.timing
@pytest.mark.timeout(90)
def test_a_write_flood_from_another_process_is_refused_at_the_rate_and_the_loop_keeps_its_time(running):
    host, server = running
    address = urlsplit(server.url)
    seconds = 4.0
    idle_p99, idle_ticks = control_lateness_p99_ms(host, seconds)
    flood = subprocess.Popen([sys.executable, "-c", FLOOD, address.hostname, str(address.port), TOKEN, str(seconds)],
                             stdout=subprocess.PIPE, text=True)
    flood_p99, flood_ticks = control_lateness_p99_ms(host, seconds)
    statuses = {int(status): count for status, count in json.loads(flood.communicate(timeout=30)[0]).items()}
    requests = sum(statuses.values())
    print(f"Control p99 lateness idle {idle_p99:.2f} ms, under {requests / seconds:.0f} writes/s {flood_p99:.2f} ms; "
          f"answers {statuses}; ticks idle {idle_ticks}, flood {flood_ticks}")
    assert statuses.get(200, 0) <= WRITES_PER_SECOND * (seconds + 1), statuses
    assert statuses.get(429, 0) > statuses.get(200, 0), "most of a flood is refused"
    assert flood_ticks >= 0.9 * 50 * seconds, "the loop ticked at its rate through the flood"
    assert flood_p99 < 20.0, f"p99 lateness {flood_p99:.2f} ms under the flood (idle {idle_p99:.2f} ms)"
