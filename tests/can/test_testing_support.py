"""tests.support: ready-line processes and private network namespaces."""

from __future__ import annotations

import pytest

from tests.support import PeerProcessError, python_process


def test_a_peer_that_dies_before_ready_reports_its_status_and_output() -> None:
    with pytest.raises(PeerProcessError) as error:
        python_process("import sys; print('starting'); sys.exit('no bus here')", timeout=30)
    message = str(error.value)
    assert "exited with status 1" in message
    assert "starting" in message and "no bus here" in message


def test_a_silent_peer_times_out_and_is_stopped() -> None:
    with pytest.raises(PeerProcessError, match="timed out before printing 'ready'"):
        python_process("import time; time.sleep(60)", timeout=0.5)


def test_a_ready_line_may_carry_words_after_it() -> None:
    with python_process("print('ready port=5'); input()", stdin=-1) as peer:
        assert peer.wait_for_line("ready") == "ready port=5"


def test_namespace_has_only_loopback_with_multicast_routed_on_it(network_namespace) -> None:
    links = network_namespace.run(["ip", "-o", "link", "show"]).stdout.splitlines()
    assert [line.split(":")[1].strip() for line in links] == ["lo"]
    route = network_namespace.run(["ip", "route", "show", "224.0.0.0/4"]).stdout
    assert "dev lo" in route
