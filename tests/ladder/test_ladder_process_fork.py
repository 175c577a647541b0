"""``process_fork``: heavy work in the host's worker process, its result back on the loop's thread."""

from __future__ import annotations

import os
import signal
import threading
import time
from typing import Any

import pytest

from ladder import CartDefinition, CartHost, LadderLogic, use_ladder_logic
from ladder.offload import check_importable
from ladder.testing import SteppedHost
from tests import offload_work
from tests.support import time_factor

FACTOR = time_factor()


class ForkingCart(CartDefinition):
    """Calls ``process_fork(function, *args)`` every tick (a busy call site answers False) and keeps
    what came back, on which thread, and what each call answered."""

    def init(self) -> None:
        self.function = self.config["function"]
        self.args = self.config.get("args", ())
        self.results: list[tuple[Any, int]] = []
        self.answers: list[bool] = []
        self.loop_thread: int | None = None
        self.delivered = threading.Event()
        self.answers_before_delivery: list[bool] = []

    def keep(self, value: Any) -> None:
        if not self.results:
            self.answers_before_delivery = list(self.answers)
        self.results.append((value, threading.get_ident()))
        self.delivered.set()

    @use_ladder_logic(interval_ms=20)
    class Loop(LadderLogic["ForkingCart"]):
        def operation(self, iteration: int) -> None:
            cart = self.cart
            cart.loop_thread = threading.get_ident()
            if cart.function is not None:
                cart.answers.append(self.process_fork(cart.function, *cart.args, on_result=cart.keep))


def toasts_of(host) -> list[str]:
    texts: list[str] = []
    host.toasts.subscribe(texts.append)
    return texts


@pytest.mark.timeout(60)
def test_the_work_runs_in_another_process_and_its_result_comes_back_on_the_loop_thread():
    host = CartHost(ForkingCart, {"function": offload_work.pid_and_square, "args": (7,)})
    with host:
        assert host.cart.delivered.wait(20 * FACTOR), "no result came back"
        (value, thread), *_ = host.cart.results
    worker_pid, square = value
    assert square == 49
    assert worker_pid != os.getpid()
    assert thread == host.cart.loop_thread, "on_result ran on the loop's own thread"


@pytest.mark.timeout(60)
def test_a_call_site_is_busy_until_its_result_is_delivered():
    host = CartHost(ForkingCart, {"function": offload_work.take_time, "args": (0.4,)})
    with host:
        assert host.cart.delivered.wait(20 * FACTOR)
    answers_until_result = host.cart.answers_before_delivery
    # The first tick sent the call; every tick until its result was delivered was refused.
    assert answers_until_result[0] is True
    assert answers_until_result[1:].count(True) == 0, answers_until_result
    assert len(answers_until_result) >= 10, "the loop ticked on while the worker worked"


@pytest.mark.timeout(60)
def test_an_exception_in_the_worker_is_a_fork_failure_and_the_loop_runs_on():
    host = CartHost(ForkingCart, {"function": offload_work.fail, "args": ("no path to the goal",)})
    texts = toasts_of(host)
    broken = threading.Event()
    host.toasts.subscribe(lambda text: "Ladder fork broken" in text and broken.set())
    with host:
        assert broken.wait(20 * FACTOR), texts
        stats = host.stats()["Loop"]
    assert any(text == "Ladder fork broken: no path to the goal" for text in texts), texts
    assert stats.restarts == 0 and stats.errors == 0


def test_a_function_the_worker_cannot_import_by_name_is_refused_by_name():
    with pytest.raises(TypeError, match="top level of a module.*<lambda>"):
        check_importable(lambda: 1)

    def nested() -> None:
        pass

    with pytest.raises(TypeError, match="nested"):
        check_importable(nested)
    check_importable(offload_work.spin)  # a module-level function is fine


@pytest.mark.timeout(60)
def test_a_killed_worker_fails_its_call_and_the_next_call_starts_a_new_one():
    host = CartHost(ForkingCart, {"function": None})
    died = threading.Event()
    texts = toasts_of(host)
    host.toasts.subscribe(lambda text: "died" in text and died.set())
    with host:
        loop = host.runners[0].logic
        delivered = threading.Event()
        results: list[Any] = []

        def keep(value: Any) -> None:
            results.append(value)
            delivered.set()

        loop.priority_actions.post(lambda: loop.process_fork(offload_work.take_time, 30.0, on_result=keep))
        deadline = time.monotonic() + 20 * FACTOR
        while host.process_worker.pid is None and time.monotonic() < deadline:
            time.sleep(0.01)  # polling for the worker's start: it has no event of its own
        first_pid = host.process_worker.pid
        assert first_pid is not None, "the worker did not start"
        os.kill(first_pid, signal.SIGKILL)
        assert died.wait(20 * FACTOR), texts
        loop.priority_actions.post(lambda: loop.process_fork(offload_work.pid_and_square, 3, on_result=keep))
        assert delivered.wait(20 * FACTOR), texts
    assert any("the worker process died (exit code -9)" in text for text in texts), texts
    (second_pid, nine), = results
    assert nine == 9 and second_pid != first_pid


@pytest.mark.timeout(60)
def test_stop_kills_a_call_still_running_within_its_budget():
    host = CartHost(ForkingCart, {"function": offload_work.take_time, "args": (60.0,)})
    host.start()
    deadline = time.monotonic() + 20 * FACTOR
    while host.process_worker.pid is None and time.monotonic() < deadline:
        time.sleep(0.01)  # polling for the worker's start: it has no event of its own
    assert host.process_worker.pid is not None
    began = time.monotonic()
    host.stop()
    took = time.monotonic() - began
    assert host.process_worker.pid is None, "the worker process outlived the stop"
    assert took < 5.0 * FACTOR, took


@pytest.mark.timeout(60)
def test_on_the_stepped_host_the_result_arrives_on_a_later_tick():
    host = SteppedHost(ForkingCart, {"function": offload_work.pid_and_square, "args": (5,)})
    with host:
        host.advance(0)
        deadline = time.monotonic() + 20 * FACTOR
        while not host.cart.results and time.monotonic() < deadline:
            host.cart.delivered.wait(0.05)  # the worker answers in real time; the ticks are stepped
            host.advance(20)
        (value, thread), = host.cart.results
    assert value[1] == 25 and thread == threading.get_ident()
    answers = host.cart.answers_before_delivery
    assert answers[0] is True and not any(answers[1:]), answers


PATH_PLUGIN = '''
import os
from dataclasses import dataclass


@dataclass
class Goal:
    x: float
    y: float


def plan(goal):
    return os.getpid(), [(0.0, 0.0), (goal.x, goal.y)]
'''


@pytest.mark.timeout(60)
def test_a_function_of_a_plugin_loaded_from_a_path_and_its_own_argument_types_reach_the_worker(tmp_path):
    import importlib.util
    import sys

    path = tmp_path / "planner_plugin.py"
    path.write_text(PATH_PLUGIN)
    name = "ladder_plugin_planner_plugin_test"  # as ladder loads a path plugin: not importable by name
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
        host = CartHost(ForkingCart, {"function": module.plan, "args": (module.Goal(2.0, 3.0),)})
        with host:
            assert host.cart.delivered.wait(20 * FACTOR), "no result came back"
            ((worker_pid, route), _thread), *_ = host.cart.results
    finally:
        del sys.modules[name]
    assert worker_pid != os.getpid() and route == [(0.0, 0.0), (2.0, 3.0)]


@pytest.mark.timeout(60)
def test_ctrl_c_on_the_guides_planner_leaves_no_process_and_no_traceback():
    import re
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    ladder = subprocess.Popen(
        [sys.executable, "-m", "ladder", "run", "docs/examples/planner/planner.py:PlannerCart",
         "--config", "docs/examples/planner/planner.toml", "--status"],
        cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,  # a process group of its own, as a terminal's foreground job is
    )
    try:
        for line in ladder.stdout:  # a status line a second: wait for a route from the worker
            if re.search(r"plans [1-9]", line):
                break
        else:
            pytest.fail("the planner never brought a route back")
        os.killpg(ladder.pid, signal.SIGINT)  # Ctrl-C: the whole group, the worker included
        _, stderr = ladder.communicate(timeout=30)
    finally:
        if ladder.poll() is None:
            os.killpg(ladder.pid, signal.SIGKILL)
            ladder.wait()
    assert ladder.returncode == 0, stderr[-3000:]
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr[-3000:]
    # Nothing of the group is left soon after, the worker process and its forkserver included
    # (they end on the closed pipes of the process that started them).
    deadline = time.monotonic() + 10 * FACTOR
    left = group_members(ladder.pid)
    while left and time.monotonic() < deadline:
        time.sleep(0.05)  # polling /proc: a process of another parent has no event to wait on
        left = group_members(ladder.pid)
    assert not left, left


def group_members(group: int) -> list[str]:
    """The command lines of the live processes in process group ``group``."""
    from pathlib import Path

    members = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == group and fields[0] != "Z":
            members.append((stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"))
    return members


@pytest.mark.timeout(60)
def test_the_worker_ignores_ctrl_c_which_reaches_the_whole_process_group():
    from ladder.offload import ProcessWorker, check_importable

    worker = ProcessWorker("ctrl-c-test")
    answers: list[tuple[bool, Any]] = []
    answered = threading.Event()

    def done(ok: bool, value: Any) -> None:
        answers.append((ok, value))
        answered.set()

    try:
        worker.submit(check_importable(offload_work.pid_and_square), (2,), done)
        assert answered.wait(20 * FACTOR)
        first_pid = answers[0][1][0]
        os.kill(first_pid, signal.SIGINT)  # what a Ctrl-C in the cart's terminal sends it too
        answered.clear()
        worker.submit(check_importable(offload_work.pid_and_square), (3,), done)
        assert answered.wait(20 * FACTOR)
    finally:
        worker.stop(5.0)
    assert answers[1] == (True, (first_pid, 9)), "the same worker answered: it did not die of the Ctrl-C"
