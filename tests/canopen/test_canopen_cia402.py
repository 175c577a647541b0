"""The CiA 402 tables shared by the driver and the simulated drive."""

from __future__ import annotations

import pytest

from drivers.base import WantedState
from drivers.canopen.cia402 import (
    STATUSWORD_OF_STATE,
    Cia402State,
    Controlword,
    decode_statusword,
    next_controlword,
    transition,
)


@pytest.mark.parametrize(
    ("statusword", "state"),
    [
        (0x0040, Cia402State.SWITCH_ON_DISABLED),
        (0x0250, Cia402State.SWITCH_ON_DISABLED),
        (0x0021, Cia402State.READY_TO_SWITCH_ON),
        (0x0023, Cia402State.SWITCHED_ON),
        (0x0027, Cia402State.OPERATION_ENABLED),
        (0x0637, Cia402State.OPERATION_ENABLED),
        (0x0007, Cia402State.QUICK_STOP_ACTIVE),
        (0x000F, Cia402State.FAULT_REACTION_ACTIVE),
        (0x0008, Cia402State.FAULT),
        (0x0000, Cia402State.NOT_READY_TO_SWITCH_ON),
    ],
)
def test_statusword_decodes_to_the_standard_state(statusword: int, state: Cia402State) -> None:
    assert decode_statusword(statusword) is state


def test_master_steps_reach_operation_enabled_in_three_transitions() -> None:
    state, previous, steps = Cia402State.SWITCH_ON_DISABLED, 0, 0
    while state is not Cia402State.OPERATION_ENABLED:
        controlword = next_controlword(state, WantedState.ENABLED, False, previous)
        state, previous = transition(state, controlword, previous), controlword
        steps += 1
    assert steps == 3
    assert decode_statusword(STATUSWORD_OF_STATE[state]) is state


def test_fault_reset_is_a_rising_edge() -> None:
    assert next_controlword(Cia402State.FAULT, WantedState.ENABLED, True, 0) == Controlword.FAULT_RESET
    # bit 7 already high: low first, so the next one is an edge
    assert next_controlword(Cia402State.FAULT, WantedState.ENABLED, True, 0x80) == 0
    assert transition(Cia402State.FAULT, 0x80, 0x80) is Cia402State.FAULT
    assert transition(Cia402State.FAULT, 0x80, 0x00) is Cia402State.SWITCH_ON_DISABLED
    assert next_controlword(Cia402State.FAULT, WantedState.ENABLED, False, 0) == 0


def test_quick_stop_and_disable_commands() -> None:
    assert transition(Cia402State.OPERATION_ENABLED, 0x02, 0x0F) is Cia402State.QUICK_STOP_ACTIVE
    assert transition(Cia402State.QUICK_STOP_ACTIVE, 0x00, 0x02) is Cia402State.SWITCH_ON_DISABLED
    assert next_controlword(Cia402State.OPERATION_ENABLED, WantedState.DISABLED, False, 0x0F) == 0x06
    assert next_controlword(Cia402State.QUICK_STOP_ACTIVE, WantedState.ENABLED, False, 0x02) == 0x00
