"""Ladder: a cyclic-loop host for cart plugins (the Python form of LadderLogic).

A cart plugin subclasses :class:`CartDefinition`, declares IO fields, connects to hardware in
``init()`` and declares timed loops as nested :class:`LadderLogic` subclasses decorated with
:func:`use_ladder_logic`. :class:`CartHost` runs each loop on its own thread at its interval;
``ladder.testing.SteppedHost`` runs them on a fake clock for tests.

``ladder`` knows no bus and imports nothing of the project's other packages (``drivers``,
``bench``, ``carts``); it finds carts, simulators and the bench through entry points
(:mod:`ladder.plugins`). :mod:`ladder.session` is what a run of a cart is; :mod:`ladder.cli` the
command around it.
"""

from ladder.cart import CartDefinition, discover_loops
from ladder.errors import (
    CartInitError,
    DeclarationError,
    FieldValueError,
    HostStateError,
    LadderError,
    StoppedDuringInitError,
)
from ladder.fields import FieldKind, IOField, fields_of, lower_io, monitor, upper_io
from ladder.host import CartHost
from ladder.logic import LadderLogic, PriorityActions
from ladder.parameters import LoopParameters, use_ladder_logic
from ladder.stats import Distribution, LoopError, LoopState, LoopStats
from ladder.toasts import Toast, Toasts

__all__ = [
    "CartDefinition",
    "CartHost",
    "CartInitError",
    "DeclarationError",
    "Distribution",
    "FieldKind",
    "FieldValueError",
    "HostStateError",
    "IOField",
    "LadderError",
    "LadderLogic",
    "LoopError",
    "LoopParameters",
    "LoopState",
    "LoopStats",
    "PriorityActions",
    "StoppedDuringInitError",
    "Toast",
    "Toasts",
    "discover_loops",
    "fields_of",
    "lower_io",
    "monitor",
    "upper_io",
    "use_ladder_logic",
]
