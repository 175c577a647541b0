"""Running a replay: the recorded writes and bench faults, at their recorded times, into the cart on
its bench config, the new run recorded.

:func:`plan_replay` reads the recording and checks everything before anything starts: the cart
(the recording's, or ``cart=``) has every upper IO field the recording writes and takes each
value; the bench config (``config=``; else the config the run was recorded with, kept in the
recording's metadata as ``effective_config``, when it is a bench config: a bench's, or a
scenario's with its ``[config]`` table, whether or not their files are still there; else, for an
older recording without it, the scenario's file with its ``[config]`` table, or the recorded
config file when it is a bench config; else the cart's own bench config) has a ``[bench]`` table
whose simulators offer every recorded fault. Errors are :class:`LadderError` naming the
recording, the time and the field or fault.

A field recording (``ladder run --record`` on real drives) holds the writes but not what the
world did (a battery running low, a drive faulting): those are not replayed, and the plan says so.

:func:`run_replay` runs the plan: simulators, host, a recording of the new run, then on a thread
of its own each write (``host.write_field(..., source="replay")``) and each fault
(``peers.inject``) at its time in seconds since the loops started, the loops' start being the
new run's; the run lasts as long as the recorded one (to its loops' stop). The bench config's
own script is not run: the recorded writes are the script.
"""

from __future__ import annotations

import copy
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ladder.errors import CartInitError, FieldValueError, LadderError
from ladder.fields import FieldKind, fields_of
from ladder.host import CartHost
from ladder.plugins import config_search_path, load_cart_class, packaged_configs
from ladder.recording import Recording, RecordingSettings, read_recording
from ladder.recording.reader import RecordedFault, RecordedWrite, RecordingData
from ladder.session import (
    RECORDED_DEVICES_INTERVAL_S,
    CartRun,
    bench_config,
    bench_module,
    check_bench,
    read_config,
    start_bench_peers,
    toast_simulator_death,
)

logger = logging.getLogger("ladder.replay")

#: The source of the replay's writes (``FieldWrite.source``).
REPLAY_SOURCE = "replay"


@dataclass
class ReplayPlan:
    """What a replay will do: the recording, the cart run, the writes and faults, how long."""

    recording: RecordingData
    run: CartRun
    writes: list[RecordedWrite]
    faults: list[RecordedFault]
    duration_s: float
    scenario: Any = None  # the scenario file loaded for an older recording (its config patch), or None
    notes: list[str] = field(default_factory=list)
    #: The run's config is the one recorded with it (``effective_config``), not read from a file.
    config_recorded: bool = False

    @property
    def scenario_name(self) -> str | None:
        """The scenario the recording was made of (also through a replay of it), or None."""
        if self.scenario is not None:
            return str(self.scenario.name)
        return self.recording.run.get("scenario")

    @property
    def config_patch(self) -> dict[str, Any]:
        """That scenario's ``[config]`` table in the replay's config ({} for none, or a config
        given with ``--config``)."""
        if self.scenario is not None:
            return dict(self.scenario.config_patch)
        if not self.config_recorded:
            return {}
        patch = _json_metadata(self.recording, "config_patch")
        return patch if isinstance(patch, dict) else {}

    @property
    def device_interval_s(self) -> float:
        """How often the recorded run sampled its devices (a scenario every 20 ms, ``ladder
        bench`` every 0.1 s): the replay samples as often, so that both see the same transitions."""
        gaps = sorted(b[0] - a[0] for name, samples in self.recording.timeline.series.items()
                      if ":" in name and not name.startswith("loop:") for a, b in zip(samples, samples[1:]))
        gap = gaps[len(gaps) // 2] if gaps else RECORDED_DEVICES_INTERVAL_S
        return min(RECORDED_DEVICES_INTERVAL_S, max(0.005, gap))

    @property
    def bench_recording(self) -> bool:
        """Whether the recording was made on a bench (it holds simulated devices' samples)."""
        return any(":" in name and not name.startswith("loop:") for name in self.recording.timeline.series)


def recorded_stop_s(data: RecordingData) -> float:
    """When the recorded run's loops stopped (s since they started), or the recording's end."""
    stops = [event.time for event in data.timeline.events if event.kind == "stop"]
    return stops[-1] if stops else data.duration_s


def _recorded_writes(data: RecordingData) -> list[RecordedWrite]:
    """The writes; from an older recording with no write events, its script's and scenario's
    ``set`` events."""
    writes = data.writes
    if writes:
        return writes
    older = []
    for event in data.timeline.events:
        if event.kind == "set" and isinstance(event.detail.get("values"), dict):
            older += [RecordedWrite(event.time, name, value, None, "set") for name, value in event.detail["values"].items()]
    return older


def _json_metadata(data: RecordingData, key: str) -> Any:
    """A JSON value of the recording's ``ladder.run`` metadata, or None (absent or unreadable)."""
    text = data.run.get(key)
    if not text:
        return None
    try:
        return json.loads(text)
    except ValueError:
        logger.warning("%s: its ladder.run metadata %s is not JSON: left out", data.path, key)
        return None


def recorded_config(data: RecordingData) -> dict[str, Any] | None:
    """The config the recorded run started with (after a scenario's ``[config]``), or None for a
    recording made before recordings kept it."""
    config = _json_metadata(data, "effective_config")
    return config if isinstance(config, dict) else None


def _recorded_config_run(data: RecordingData, target: str, config: dict[str, Any]) -> CartRun:
    """The cart run on the config recorded with ``data`` (read from no file)."""
    run = CartRun(target, None, bench=False, patch=lambda _nothing: copy.deepcopy(config))
    run.bench_table = (run.raw_config or {}).get("bench")
    run.config_path = data.run.get("config")
    run.source = f"{data.path}: the config recorded with it"
    return run


def _scenario_of(data: RecordingData, cart: str | None) -> Any:
    """The scenario a scenario's recording was made of, loaded (for its config), or None."""
    if data.run.get("command") != "scenario":
        return None
    from ladder.scenario import ScenarioError, load_scenario

    source = data.run.get("source", "")
    if not source or not Path(source).is_file():
        raise LadderError(f"{data.path}: a recording of scenario {data.run.get('scenario', '?')!r}, whose file "
                          f"{source!r} is not there: give the bench config to replay on with --config FILE")
    seed = data.run.get("seed")
    row = str(data.run.get("row", ""))  # a row of a scenario file's [table]
    try:
        return load_scenario(source, cart=cart, seed=int(seed) if seed and seed.isdigit() else None,
                             row=int(row) if row.isdigit() else None)
    except ScenarioError as error:
        raise LadderError(f"{data.path}: the scenario it was recorded from does not load now "
                          f"(give --config FILE to replay on a bench config instead): {error}") from None


def _bench_config_path(data: RecordingData, target: str, notes: list[str]) -> str:
    """The bench config to replay on when none is given (see the module docstring)."""
    recorded = data.run.get("config")
    if recorded and Path(recorded).is_file() and (read_config(recorded) or {}).get("bench") is not None:
        return recorded
    cart_class = load_cart_class(target)
    packaged = packaged_configs(cart_class).get("bench")
    if packaged is None:
        raise LadderError(f"{data.path}: no bench config to replay on (the recorded config {recorded!r} is not "
                          f"a bench config, and there is none at {config_search_path(cart_class, 'bench')}): "
                          "give one with --config FILE")
    if recorded:
        notes.append(f"the recorded config {recorded} is not a bench config: replaying on {packaged}")
    return str(packaged)


def plan_replay(path: str | Path, *, cart: str | None = None, config: str | None = None) -> ReplayPlan:
    """Read ``path`` and check the replay (see the module docstring); a :class:`LadderError`
    names what is wrong."""
    data = read_recording(path)
    if "cart" not in data.run or not data.fields:
        raise LadderError(f"{data.path}: not a recording of a ladder run (no ladder.run metadata with the cart and "
                          "its fields)")
    target = cart or data.run.get("target") or data.run.get("cart_class", "")
    notes = [f"note: {problem}" for problem in data.problems]
    writes = _recorded_writes(data)
    _check_cart(data, load_cart_class(target), writes)  # before its config: another cart's is said so
    scenario = None
    recorded = recorded_config(data) if config is None else None
    config_recorded = recorded is not None and recorded.get("bench") is not None
    if recorded is not None and config_recorded:
        run = _recorded_config_run(data, target, recorded)
        source = data.run.get("source")
        if data.run.get("command") == "scenario" and source and not Path(source).is_file():
            notes.append(f"note: the scenario file {source} is not there: replaying on the config recorded with it")
    else:
        scenario = None if config is not None else _scenario_of(data, cart)
        if scenario is not None:
            run = scenario.run
        else:
            run = CartRun(target, config or _bench_config_path(data, target, notes), bench=True)
    if run.bench_table is None:
        raise LadderError(f"{run.source}: has no [bench] table: a replay runs on the simulated peers a bench "
                          "config names")
    settings = check_bench(run, run.source)
    faults = data.faults
    vocabulary = bench_module(run, run.source).BenchVocabulary(settings.simulators, run.config or {})
    for fault in faults:
        try:
            vocabulary.check_fault(fault.simulator, fault.device.partition(":")[2], fault.fault, fault.arguments,
                                   f"{data.path}: {fault.kind} at {fault.time:.3f} s")
        except ValueError as error:
            raise LadderError(f"{error} (the bench config {run.source} has not the recorded run's simulators?)") from None
    recorded_cart = data.run.get("cart")
    if recorded_cart != run.cart_class.__name__:
        notes.append(f"note: a recording of cart {recorded_cart}, replayed on {run.cart_class.__name__}")
    plan = ReplayPlan(data, run, writes, faults, recorded_stop_s(data), scenario, notes,
                      config_recorded=config_recorded)
    if not plan.bench_recording:
        notes.append(f"note: a field recording: its {len(writes)} writes are replayed, not what the world did (a "
                     "battery running low, a drive faulting, a cable cut are not in it); a decision the world "
                     "caused diverges, so compare those the writes decide (--compare)")
    return plan


def _check_cart(data: RecordingData, cart_class: type, writes: list[RecordedWrite]) -> None:
    """The cart must be the recorded one's kin: the same upper IO fields for the recorded writes,
    each value taken by the field's rules."""
    fields = {item.name: item for item in fields_of(cart_class)}
    upper = {name: item for name, item in fields.items() if item.kind is FieldKind.UPPER_IO}
    recorded = {item["name"]: item.get("kind") for item in data.fields}
    common = [name for name, kind in recorded.items() if name in fields and fields[name].kind.value == kind]
    if not common:
        raise LadderError(f"{data.path}: a recording of cart {data.run.get('cart')} (fields: {', '.join(recorded)}), "
                          f"not of {cart_class.__name__}, which has none of them: name the recorded cart with --cart "
                          f"({data.run.get('target') or data.run.get('cart_class')})")
    for write in writes:
        where = f"{data.path}: write at {write.time:.3f} s: {write.field}"
        if write.field not in upper:
            raise LadderError(f"{where}: not an upper_io field of {cart_class.__name__} (upper_io: "
                              f"{', '.join(upper) or 'none'}): a recording of cart {data.run.get('cart')}")
        try:
            upper[write.field].coerce(write.value, parse_text=False)
        except FieldValueError as error:
            raise LadderError(f"{where}: {error.problem}") from None


@dataclass
class ReplayRun:
    """How the replay's run went: its recording's path, what went wrong doing it."""

    recording_path: Path
    report: Any = None  # the RecordingReport
    error: str | None = None  # the run failed as a whole (simulators, init())
    problems: list[str] = field(default_factory=list)  # a write or fault that could not be done
    interrupted: bool = False
    kept: bool = True  # the new run's recording stays (False: it was a temporary file)


def run_replay(plan: ReplayPlan, record: RecordingSettings, stop: threading.Event | None = None) -> ReplayRun:
    """Run ``plan`` on its bench, recording to ``record`` (see the module docstring)."""
    stop = stop or threading.Event()
    outcome = ReplayRun(record.path)
    run = plan.run
    try:
        peers, _ = start_bench_peers(run)
    except LadderError:
        raise
    except Exception as error:  # noqa: BLE001 - a bus or pty that cannot be had: the run fails, saying why
        outcome.error = f"the bench simulators could not start: {error}"
        return outcome
    host: CartHost | None = None
    recording = None
    actions_stop = threading.Event()
    actions: threading.Thread | None = None
    try:
        host = CartHost(run.cart_class, bench_config(run, peers))
        toast_simulator_death(peers, host)
        interval_s = plan.device_interval_s
        peers.start_sampling(interval_s)
        recording = Recording(host, record, run_info={
            "command": "replay", "replay_of": str(plan.recording.path), "target": run.target,
            "config": run.config_path, "scenario": plan.scenario_name,
            "source": plan.scenario.source if plan.scenario is not None else plan.recording.run.get("source"),
            "effective_config": run.raw_config, "config_patch": plan.config_patch or None,
        }).start()
        try:
            host.start()
        except CartInitError as error:
            outcome.error = str(error)
            return outcome
        origin = min(runner.origin_ns for runner in host.runners) / 1e9
        sampler = threading.Thread(target=_sample_devices, args=(peers, recording, interval_s, actions_stop),
                                   name="replay-devices", daemon=True)
        sampler.start()
        actions = threading.Thread(target=_act, args=(plan, host, peers, recording, origin, actions_stop, outcome),
                                   name="replay-actions", daemon=True)
        actions.start()
        logger.info("replaying %s: %d writes, %d faults over %.1f s", plan.recording.path, len(plan.writes),
                    len(plan.faults), plan.duration_s)
        outcome.interrupted = stop.wait(max(0.0, origin + plan.duration_s - time.monotonic()))
    finally:
        actions_stop.set()
        if actions is not None:
            actions.join(5.0)
            sampler.join(5.0)
        if host is not None:
            host.stop()
            if host.stop_faults and outcome.error is None:
                outcome.error = "the stop was not clean: " + "; ".join(host.stop_faults)
        if recording is not None:
            outcome.report = recording.stop()
        if peers.failure is not None and outcome.error is None:
            outcome.error = f"the bench did not run what it was asked: {peers.failure}"
        peers.stop()
    return outcome


def _sample_devices(peers: Any, recording: Recording, interval_s: float, stop: threading.Event) -> None:
    """The simulated devices' states into the recording every ``interval_s`` (as a scenario samples)."""
    next_at = time.monotonic()
    while True:
        try:
            for at, devices in peers.take_samples():
                recording.add_devices(at, devices)
        except Exception as error:  # noqa: BLE001 - the simulators going at the stop: no sample
            logger.debug("replay: device samples: %s", error)
        next_at = max(next_at + interval_s, time.monotonic() - interval_s)
        if stop.wait(max(0.0, next_at - time.monotonic())):
            return


def _act(plan: ReplayPlan, host: CartHost, peers: Any, recording: Recording, origin: float,
         stop: threading.Event, outcome: ReplayRun) -> None:
    """Each write and fault at its time after ``origin`` (writes first at one instant, as recorded);
    each fault recorded as the scenario's were, so a replay's recording replays too."""
    actions: list[tuple[float, int, Any]] = [(write.time, 0, write) for write in plan.writes]
    actions += [(fault.time, 1, fault) for fault in plan.faults]
    for at_s, _, action in sorted(actions, key=lambda item: item[:2]):
        if stop.wait(max(0.0, origin + at_s - time.monotonic())):
            return
        try:
            if isinstance(action, RecordedWrite):
                host.write_field(action.field, action.value, source=REPLAY_SOURCE)
            else:
                applied = peers.inject(action.simulator, action.device.partition(":")[2], action.fault,
                                       **action.arguments)
                detail = {"device": action.device, "fault": action.fault}
                if action.kind == "fault":
                    detail.update(ends=action.ends, arguments=action.arguments)
                recording.add_event(action.kind, f"{action.kind} {action.device} {action.fault} (replay)",
                                    step=action.step, detail=detail, at_monotonic=applied)
        except Exception as error:  # noqa: BLE001 - that action's failure; the replay goes on
            what = (f"write {action.field} = {action.value!r}" if isinstance(action, RecordedWrite)
                    else f"{action.kind} {action.device} {action.fault}")
            problem = f"at {at_s:.3f} s: {what} failed: {type(error).__name__}: {error}"
            logger.error("replay: %s", problem)
            outcome.problems.append(problem)
