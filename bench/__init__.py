"""The simulated bench: the peers a bench run starts, read from a config's ``[bench]`` table.

The package knows ``drivers`` (whose simulators it starts) and ``ladder`` (its config and error
types), never a cart. ``ladder`` reaches it through the ``ladder.bench`` entry point (``peers``),
so third-party carts and their bench configs use it unchanged. Its rooms: :mod:`bench.config` (the
``[bench]`` table, its placeholders, the generated key table), :mod:`bench.peers` (where the
simulators run, and :class:`BenchPeers`), :mod:`bench.child` (the child process and its control
channel), :mod:`bench.faults` (the vocabulary of faults and observed keys),
:mod:`bench.control` (faults carried out, devices read) and :mod:`bench.kinds` (simulator kinds
of a plugin's own: ``register_simulator_kind`` or the ``ladder.bench_simulators`` entry point group).

A bench config is a cart's deployment config pointed at simulated drives, plus a ``[bench]``
table saying which simulators to start and, optionally, a script of upper IO writes::

    [bench]
    simulators_in = "auto"        # "cart" (this process), "process" (one child process), "auto"

    [[bench.simulator]]
    kind = "canopen"              # CiA 402 drives and BMSs on a python-can bus
    bus = { interface = "virtual", channel = "diff-drive-bench" }
    drives = [1, 2]
    bms = [10]

    [[bench.simulator]]
    kind = "modbus"               # a Modbus drive and/or BMS, TCP on loopback or RTU on a pty
    name = "vfd"                  # its values are ${vfd.port} (TCP) or ${vfd.serial_port} (RTU)
    drive_table = "traction"      # the cart table whose [traction.registers] map the drive uses

    [[bench.simulator]]
    kind = "serial"               # an ODrive-style ASCII controller on a pty pair
    name = "odrive"               # its value is ${odrive.port}: the path the driver opens

    [[bench.script]]
    at_s = 1.0                    # seconds after the loops started
    set = { linear_velocity_cmd = 0.5 }

Every key of every kind, with its type, default, range and unit, and what each simulated device
does (the batteries' discharge model among it) is in one table in ``docs/plugin-guide.md``,
generated from the settings classes below by :func:`bench_keys_markdown`
(``python -m bench keys``); a test keeps the guide equal to it. A ``modbus`` entry with
``bms_id`` and no ``drive_id`` / ``drive_table`` simulates a BMS alone.

Strings of the form ``${NAME.KEY}`` anywhere in the cart's tables are replaced with what the
simulators report once started (a whole-string placeholder takes the value's own type, so
``port = "${vfd.port}"`` becomes an integer).

``auto`` runs the simulators in a child process (Modbus, serial, CAN on SocketCAN or
udp_multicast), so their Python work does not compete with the cart's loops for the GIL. A
``virtual`` CAN bus exists inside one process only; its nodes go to the child process too when
the cart reaches their bus through the placeholders (``bus = { interface = "${can.interface}",
channel = "${can.channel}" }``), over a bus that crosses processes:

- SocketCAN ``vcan0`` where this machine has it up (the simulator's bus becomes ``socketcan`` /
  ``vcan0``);
- elsewhere (a laptop: no kernel CAN, no root) the virtual channel inside the child process,
  carried to the cart by a :class:`~drivers.canhub.CanHub` on a Unix socket in a private
  directory (this user only, no TCP): the placeholders become ``ladder_hub`` / the socket's path.

A cart whose tables name the ``virtual`` bus themselves keeps the nodes in its process, and so
does ``simulators_in = "cart"`` (for stepping and debugging both sides in one process; the
placeholders are then the virtual bus). ``python -m bench peers --config FILE`` (or
``--spec JSON``, as the bench
starts it) runs them in a process of their own; with ``--trace`` it prints one
``event`` line per change of a simulated drive's enable state or command (used by the tests to
watch a cart from the drive's side).

Scenarios (``ladder.scenario``) inject faults and observe devices through :class:`BenchPeers`
(``inject``, ``start_sampling``, ``take_samples``, ``observe``; the vocabulary is in
:mod:`bench.faults`): direct calls for simulators in the cart's process; for those in the
child process, ``--control`` makes its stdin a JSON-lines channel (``{"id": 1, "command":
"inject", ...}``, ``"sample"``, ``"observe"``), answered on stdout with ``{"id": 1, "ok": true,
"time": ...}`` or ``{"id": 1, "error": ...}`` and followed by ``{"sample": t, "devices": {...}}``
lines while sampling; the end of stdin stops it.
"""

from __future__ import annotations

from bench.config import (
    BenchSettings,
    bench_keys_markdown,
    expected_values,
    read_bench_settings,
    substitute,
)
from bench.faults import BenchVocabulary
from bench.peers import BenchPeers, start_bench

__all__ = [
    "BenchPeers",
    "BenchSettings",
    "BenchVocabulary",
    "bench_keys_markdown",
    "expected_values",
    "read_bench_settings",
    "start_bench",
    "substitute",
]
