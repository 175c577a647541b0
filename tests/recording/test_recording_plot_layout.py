"""The picture of a recording, judged through matplotlib's objects: a panel per unit (a value in
degrees never on the rpm axis), state bands for true/false and text fields and for a drive's
CiA 402 state, each value labelled, and write labels that never cover one another."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest

from ladder import CartDefinition, CartHost, LadderLogic, lower_io, upper_io, use_ladder_logic
from ladder.recording import Recording, RecordingSettings, read_recording
from ladder.recording.plot import recording_figure

pytestmark = pytest.mark.timeout(60)
STOP_REASONS = ("none", "operator", "bumper")


class PlottedCart(CartDefinition):
    speed_cmd = upper_io(0.0, unit="m/s")
    speed = lower_io(0.0, unit="m/s")
    low_battery = lower_io(False)
    stop_reason = lower_io("none")
    heading = lower_io(0.0, unit="°")  # degrees spelt as a sign: on the same panel as a key's "deg"

    def init(self) -> None:
        self.ticked = threading.Event()

    @use_ladder_logic(interval_ms=20)
    class Control(LadderLogic["PlottedCart"]):
        def operation(self, iteration: int) -> None:
            cart = self.cart
            cart.speed = cart.speed_cmd
            cart.heading = float(iteration)
            cart.low_battery = 20 <= iteration < 45
            cart.stop_reason = STOP_REASONS[min(iteration // 20, 2)]
            if iteration >= 70:
                cart.ticked.set()


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Any:
    path = tmp_path_factory.mktemp("plot") / "run.mcap"
    host = CartHost(PlottedCart)
    recording = Recording(host, RecordingSettings(path), recorders=False).start()
    host.start()
    began = time.monotonic()
    for index in range(12):  # twelve writes in 0.24 s: their labels would be stacked on each other
        recording.add_event("set", f"speed_cmd = {index / 10:.1f} (bench script)", at_monotonic=began + 0.3 + index * 0.02)
    states = ("SWITCH_ON_DISABLED", "READY_TO_SWITCH_ON", "OPERATION_ENABLED", "FAULT")
    for index in range(15):
        recording.add_devices(began + 0.1 * index, {
            "can:left": {"commanded_velocity": 100.0 * index, "cia402_state": states[min(index // 4, 3)]},
            "servo:servo": {"position_deg": 2.5 * index},
        })
    host.cart.speed_cmd = 0.5
    assert host.cart.ticked.wait(10)
    host.stop()
    recording.stop()
    return read_recording(path)


def axes_by_ylabel(figure: Any) -> dict[str, Any]:
    return {axis.get_ylabel(): axis for axis in figure.axes}


def test_each_unit_has_its_own_panel(recording: Any) -> None:
    figure = recording_figure(recording, ["speed_cmd", "speed", "can:left.commanded_velocity",
                                          "servo:servo.position_deg", "heading", "loop:Control.lateness_ms"])
    axes = axes_by_ylabel(figure)
    assert {"m/s", "rpm", "deg"} <= set(axes), sorted(axes)
    lines = {label: sorted(line.get_label() for line in axis.get_lines() if not line.get_label().startswith("_"))
             for label, axis in axes.items()}
    assert lines["m/s"] == ["speed", "speed_cmd"]
    assert lines["rpm"] == ["can:left.commanded_velocity"]
    assert lines["deg"] == ["heading", "servo:servo.position_deg"]
    assert "°" not in axes


def band_values(axis: Any, series: str, what: str) -> set[str]:
    prefix = f"{what} {series}="
    artists = [*axis.collections, *axis.texts]
    return {artist.get_gid()[len(prefix):] for artist in artists
            if (artist.get_gid() or "").startswith(prefix) and artist.get_visible()}


def test_true_false_and_text_fields_and_drive_states_are_bands_each_value_labelled(recording: Any) -> None:
    figure = recording_figure(recording)  # the default series
    axes = axes_by_ylabel(figure)
    states = axes["states"]
    assert [label.get_text() for label in states.get_yticklabels()] == [
        "low_battery", "stop_reason", "can:left.cia402_state"]
    for series, values in (("low_battery", {"true", "false"}), ("stop_reason", set(STOP_REASONS)),
                           ("can:left.cia402_state", {"SWITCH_ON_DISABLED", "READY_TO_SWITCH_ON",
                                                      "OPERATION_ENABLED", "FAULT"})):
        assert band_values(states, series, "state-band") == values, series
        assert band_values(states, series, "state-label") == values, series
    labels = {text.get_text() for text in states.texts if text.get_visible()}
    assert set(STOP_REASONS) <= labels


def test_write_labels_never_overlap_after_layout(recording: Any) -> None:
    figure = recording_figure(recording)
    renderer = figure.canvas.get_renderer()
    strip = figure.axes[0]
    writes = [text for text in strip.texts if text.get_gid() == "write-label"]
    assert len(writes) == 12
    shown = [text for text in writes if text.get_visible()]
    assert len(shown) >= 3  # stacked into rows, not all thinned away
    boxes = [text.get_window_extent(renderer) for text in shown]
    for first in range(len(boxes)):
        for second in range(first + 1, len(boxes)):
            assert not boxes[first].overlaps(boxes[second]), (shown[first].get_text(), shown[second].get_text())
    hidden = len(writes) - len(shown)
    notes = [text.get_text() for text in strip.texts if text.get_text().startswith("labels not shown")]
    assert notes == ([f"labels not shown (too close to others): {hidden} write(s), 0 toast(s)"] if hidden else [])


def test_the_picture_is_written(recording: Any, tmp_path: Path) -> None:
    from ladder.recording.plot import plot_recording

    written = plot_recording(recording, tmp_path / "run.png")
    assert written.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
