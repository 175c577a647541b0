"""Running a scenario: the bench's simulators, the cart under :class:`~ladder.host.CartHost`, the
steps on the host's clock, a timeline recorded throughout, then every expectation judged on it.

A run always lasts ``duration_s`` from the moment the loops started, whatever happens, so the
evidence is whole; expectations are judged after it. Steps run on a thread of their own at their
times (seconds after the loops started, on ``time.monotonic()``); a fault with ``for_s`` has its
end injected then; a repeating step runs at each of its times; a loop fault goes to
``host.inject_loop_fault``. What goes wrong running a step (a fault the simulator could not carry
out, a write meant to be refused that was taken) is that step's failure; a cart whose ``init()``
fails, or simulators that cannot start, fail the run. The simulators outlive the cart's
``shutdown()``: the devices are read once it returned, for the after-shutdown expectations.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from ladder.errors import CartInitError, FieldValueError, LadderError
from ladder.fields import fields_of
from ladder.host import CartHost
from ladder.scenario.expectations import judge
from ladder.scenario.model import Scenario, Step, load_scenario, load_scenarios
from ladder.scenario.results import ScenarioResult, StepReport
from ladder.scenario.timeline import Timeline, TimelineEvent, TimelineSampler, plain_value
from ladder.session import bench_config, start_bench_peers, toast_simulator_death

logger = logging.getLogger("ladder.scenario")

#: How long after ``duration_s`` a run may take to start and stop (simulators, init(), stop).
RUN_MARGIN_S = 60.0
#: How long after ``shutdown()`` returned the devices may take to show what it commanded.
AFTER_SHUTDOWN_SETTLE_S = 0.25
AFTER_SHUTDOWN_POLL_S = 0.01


class _StepRunner:
    """Runs the steps at their times on a thread of its own."""

    def __init__(self, scenario: Scenario, host: CartHost, peers: Any, timeline: Timeline,
                 reports: dict[int, StepReport]) -> None:
        self.scenario = scenario
        self.host = host
        self.peers = peers
        self.timeline = timeline
        self.reports = reports
        self.stop_event = threading.Event()
        actions: list[tuple[float, int, int, int, Step, str]] = []
        for order, step in enumerate(scenario.steps):
            for repeat, at_s in enumerate(step.repeat_times()):
                actions.append((at_s, 0, order, repeat, step, "step"))
            if step.fault is not None and step.fault.for_s is not None:
                actions.append((step.at_s + step.fault.for_s, 1, order, 0, step, "end"))
        self.actions = sorted(actions, key=lambda action: action[:4])
        self.thread = threading.Thread(target=self._run, name="scenario-steps", daemon=True)

    def _run(self) -> None:
        origin = self.timeline.origin
        for at_s, _, _, repeat, step, what in self.actions:
            if self.stop_event.wait(max(0.0, origin + at_s - time.monotonic())):
                return
            try:
                if what == "step":
                    self._do_step(step, repeat)
                else:
                    self._end_fault(step)
            except Exception as error:  # noqa: BLE001 - the step's failure, the run goes on
                now = self.timeline.since_origin(time.monotonic())
                message = f"{'ending the fault' if what == 'end' else 'running the step'} failed: " \
                          f"{type(error).__name__}: {error}"
                self.reports[step.number].errors.append(message)
                self.timeline.add_event(TimelineEvent(now, step.number, "error", message))
                logger.error("scenario %s: step %d: %s", self.scenario.name, step.number, message)

    def _do_step(self, step: Step, repeat: int = 0) -> None:
        timeline = self.timeline
        now = timeline.since_origin(time.monotonic())
        if repeat == 0:
            # A step that only expects is anchored at its own time; one that acts, when it acted.
            # A repeating step's expectations are anchored at its first repeat.
            anchor = now if step.set or step.fault is not None else step.at_s
            timeline.step_times[step.number] = anchor
            self.reports[step.number].ran_at_s = anchor
        if step.refused:
            self._write_refused(step)
        elif step.set:
            values = {name: self.host.write_field(name, value, source="scenario").value
                      for name, value in step.values(repeat).items()}
            text = ", ".join(f"{name} = {value!r}" for name, value in values.items())
            if step.every_s is not None:
                text += f" (repeat {repeat + 1} of {step.count})"
            timeline.add_event(TimelineEvent(timeline.since_origin(time.monotonic()), step.number, "set",
                                             text, {"values": values, "repeat": repeat}))
        fault = step.fault
        if fault is not None and fault.loop is not None:
            self.host.inject_loop_fault(fault.loop, count=fault.count, for_s=fault.for_s, message=fault.message)
            timeline.add_event(TimelineEvent(timeline.since_origin(time.monotonic()), step.number, "fault",
                                             fault.describe(), {"device": fault.device, "fault": fault.kind,
                                                                "ends": "raise_end" if fault.for_s else None,
                                                                "arguments": {}}))
        elif fault is not None:
            applied = self.peers.inject(fault.simulator, fault.device.partition(":")[2], fault.kind,
                                        **fault.arguments)
            timeline.add_event(TimelineEvent(timeline.since_origin(applied), step.number, "fault", fault.describe(),
                                             {"device": fault.device, "fault": fault.kind, "ends": fault.ends,
                                              "arguments": fault.arguments}))

    def _write_refused(self, step: Step) -> None:
        """Write each value as an operator would; every one must be refused, its field unchanged."""
        timeline = self.timeline
        cart = self.host.cart
        for name, value in step.set.items():
            before = getattr(cart, name)
            try:
                accepted = self.host.write_field(name, value, source="scenario").value
            except FieldValueError as error:
                after = getattr(cart, name)
                timeline.add_event(TimelineEvent(timeline.since_origin(time.monotonic()), step.number, "refused",
                                                 f"{name} = {value!r} refused: {error.problem}",
                                                 {"field": name, "value": value, "problem": error.problem}))
                if after != before:
                    raise LadderError(f"{name} changed from {before!r} to {after!r} although the write of "
                                      f"{value!r} was refused") from None
                continue
            raise LadderError(f"the write {name} = {value!r} was to be refused and was taken "
                              f"({name} is now {accepted!r})")

    def _end_fault(self, step: Step) -> None:
        fault = step.fault
        assert fault is not None
        if fault.loop is not None:  # the host ends it on its own clock; the timeline shows the span
            self.timeline.add_event(TimelineEvent(self.timeline.since_origin(time.monotonic()), step.number,
                                                  "fault_end", f"fault loop {fault.loop} raise ends",
                                                  {"device": fault.device, "fault": "raise_end"}))
            return
        assert fault.ends is not None
        applied = self.peers.inject(fault.simulator, fault.device.partition(":")[2], fault.ends)
        self.timeline.add_event(TimelineEvent(self.timeline.since_origin(applied), step.number, "fault_end",
                                              f"fault {fault.device} {fault.ends} (end of step {step.number}'s "
                                              f"{fault.kind})", {"device": fault.device, "fault": fault.ends}))


def run_scenario(
    scenario: str | Path | Scenario,
    *,
    cart: str | type | None = None,
    seed: int | None = None,
    plot: str | Path | None = None,
    record: Any = None,
    stop: threading.Event | None = None,
    row: int | None = None,
) -> ScenarioResult:
    """Run a scenario (a file, or one :func:`~ladder.scenario.load_scenario` read) to its end
    and judge it; ``cart`` runs another cart than the file names, ``seed`` replays a seed,
    ``plot`` writes the timeline picture there (a PNG file, or a folder for ``<name>.png``),
    ``record`` records the run (a ``FILE.mcap`` path or ``ladder.recording.RecordingSettings``:
    fields, ticks, toasts, diagnostics, the steps and faults as events, the devices' samples).
    ``stop``, once set, ends the run early (as ``ladder run`` stops: the stop budget, shutdown()):
    the result is judged on what ran, marked ``interrupted``, and does not pass.

    ``row`` runs that row of a file with a ``[table]`` (:func:`run_scenarios` runs them all).

    A bad scenario file raises :class:`~ladder.scenario.ScenarioError`; everything that goes
    wrong while it runs is in the result (``passed``, ``failures``, ``error``).
    """
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario, cart=cart, seed=seed, row=row)
    elif cart is not None or seed is not None:
        if scenario.path is None:
            raise LadderError("cart= and seed= need a scenario read from a file (load_scenario(path, ...))")
        scenario = load_scenario(scenario.path, cart=cart, seed=seed, row=scenario.row)
    result = _run(scenario, record, stop or threading.Event())
    if plot is not None:
        result.write_plot(plot)
    return result


def run_scenarios(
    path: str | Path,
    *,
    cart: str | type | None = None,
    seed: int | None = None,
    stop: threading.Event | None = None,
) -> list[ScenarioResult]:
    """Run every scenario of a file, one per row of its ``[table]`` (or the one), each judged on
    its own; all are checked before the first runs."""
    stop = stop or threading.Event()
    return [run_scenario(scenario, stop=stop) for scenario in load_scenarios(path, cart=cart, seed=seed)]


def _start_recording(record: Any, scenario: Scenario, host: CartHost, timeline: Timeline) -> Any:
    from ladder.recording import Recording, RecordingSettings

    settings = record if isinstance(record, RecordingSettings) else RecordingSettings(Path(record))
    run = scenario.run
    recording = Recording(host, settings, run_info={
        "command": "scenario", "scenario": scenario.name, "source": scenario.source, "seed": scenario.seed,
        "target": run.target, "config": run.config_path,
        "effective_config": run.raw_config, "config_patch": scenario.config_patch or None,
        **({"row": str(scenario.row)} if scenario.row is not None else {}),
    })
    timeline.event_listeners.append(lambda event: recording.add_event(
        event.kind, event.text, step=event.step, detail=event.detail, at_monotonic=timeline.origin + event.time))
    return recording.start()


def _run(scenario: Scenario, record: Any, stop: threading.Event) -> ScenarioResult:
    began = time.monotonic()
    run = scenario.run
    timeline = Timeline(duration_s=scenario.duration_s)
    reports = {step.number: StepReport(step) for step in scenario.steps}
    result = ScenarioResult(scenario, timeline, steps=list(reports.values()))
    logger.info("scenario %s: seed %d", scenario.name, scenario.seed)
    try:
        peers, _ = start_bench_peers(run)
    except Exception as error:  # noqa: BLE001 - a bus or pty that cannot be had: the run fails, saying why
        result.error = f"the bench simulators could not start: {error}"
        result.wall_s = time.monotonic() - began
        return result
    host: CartHost | None = None
    recording = None
    try:
        host = CartHost(run.cart_class, bench_config(run, peers))
        toast_simulator_death(peers, host)
        if record is not None:
            recording = _start_recording(record, scenario, host, timeline)
        wall_offset = time.time() - time.monotonic()
        host.toasts.subscribe(lambda toast: timeline.add_toast(
            timeline.since_origin(toast.time - wall_offset), toast.text, toast.level, toast.loop))
        try:
            host.start()
        except CartInitError as error:
            result.error = str(error)
            return result
        origins = [runner.origin_ns for runner in host.runners]
        timeline.origin = min(origins) / 1e9 if origins else time.monotonic()
        result.interrupted = _run_started(scenario, host, peers, timeline, reports, stop, recording)
        if host.stop_faults:
            result.error = "the stop was not clean: " + "; ".join(host.stop_faults)
    except LadderError as error:
        result.error = str(error)
    finally:
        if host is not None:
            host.stop()
            if host.stop_faults and result.error is None:
                result.error = "the stop was not clean: " + "; ".join(host.stop_faults)
            _look_after_shutdown(scenario, host, peers, timeline)
        if recording is not None:
            result.recording = recording.stop()
        if peers.failure is not None and result.error is None:
            result.error = f"the bench did not run what it was asked: {peers.failure}"
        peers.stop()
        result.wall_s = time.monotonic() - began
    result.expectations = [judge(expectation, timeline) for expectation in scenario.expectations]
    return result


def _look_after_shutdown(scenario: Scenario, host: CartHost, peers: Any, timeline: Timeline) -> None:
    """The devices and the fields as ``shutdown()`` left them (the simulators still run): read
    until every after-shutdown expectation holds, at most ``AFTER_SHUTDOWN_SETTLE_S`` (the last
    commands ``shutdown()`` sent take a moment to reach a simulator behind a pty or in another
    process); the last reading is judged."""
    if host.cart is None:
        timeline.after_shutdown_error = "the cart was never built"
        return
    deadline = time.monotonic() + AFTER_SHUTDOWN_SETTLE_S
    while True:
        values: dict[str, Any] = {}
        try:
            for device, state in peers.observe(fresh=True).items():
                for key, value in state.items():
                    values[f"{device}.{key}"] = plain_value(value)
        except Exception as error:  # noqa: BLE001 - the expectations on it fail, saying why
            timeline.after_shutdown_error = (f"the devices could not be read after shutdown(): "
                                             f"{type(error).__name__}: {error}")
        for field in fields_of(host.cart_class):
            values[field.name] = plain_value(getattr(host.cart, field.name))
        timeline.after_shutdown = values
        settled = all(expectation.series in values
                      and all(c.holds(values[expectation.series]) for c in expectation.comparisons)
                      for expectation in scenario.after_shutdown)
        if settled or timeline.after_shutdown_error is not None or time.monotonic() >= deadline:
            return
        time.sleep(AFTER_SHUTDOWN_POLL_S)  # polling a simulator: there is no event to wait on


def _run_started(scenario: Scenario, host: CartHost, peers: Any, timeline: Timeline,
                 reports: dict[int, StepReport], stop: threading.Event, recording: Any = None) -> bool:
    """With the loops running: sample, run the steps, wait out ``duration_s`` (or until ``stop``),
    keep the statistics. True when ``stop`` ended it early."""
    names = [f.name for f in fields_of(host.cart_class)]
    cart = host.cart
    runners = host.runners

    def read_fields() -> dict[str, Any]:
        values = {name: getattr(cart, name) for name in names}
        for runner in runners:
            stats = runner.stats
            values.update({f"loop:{runner.name}.state": runner.state.value,
                           f"loop:{runner.name}.iteration": runner.iteration,
                           f"loop:{runner.name}.ticks": stats.ticks,
                           f"loop:{runner.name}.restarts": stats.restarts,
                           f"loop:{runner.name}.errors": stats.errors})
        return values

    def take_device_samples() -> list[tuple[float, dict[str, dict[str, Any]]]]:
        samples = peers.take_samples()
        if recording is not None:
            for at, devices in samples:
                recording.add_devices(at, devices)
        return samples

    interval_s = scenario.sample_ms / 1000.0
    peers.start_sampling(interval_s)
    sampler = TimelineSampler(timeline, read_fields, take_device_samples, interval_s).start()
    steps = _StepRunner(scenario, host, peers, timeline, reports)
    steps.thread.start()
    try:
        interrupted = stop.wait(max(0.0, timeline.origin + scenario.duration_s - time.monotonic()))
    finally:
        steps.stop_event.set()
        steps.thread.join(5.0)
        sampler.stop()
        timeline.loops = {name: stats.as_dict() for name, stats in host.stats().items()}
        try:
            peers.start_sampling(0.0)
        except Exception:  # noqa: BLE001 - the child may be gone already; it is stopped next
            pass
    return interrupted
