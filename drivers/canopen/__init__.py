"""CANopen drivers: a CiA 402 drive (profile and cyclic synchronous modes, homing), a BMS battery,
and their simulated peers.

:class:`CanOpenNetwork` owns one bus (SYNC, controller heartbeat, the heartbeat-consumer
supervision of every node, EMCY records); :class:`Cia402Drive` and :class:`CanOpenBattery` attach
to it. :mod:`drivers.canopen.sim` holds
the simulated drive and BMS (``python -m drivers.canopen.sim``).
"""

from drivers.canopen.battery import CanOpenBattery
from drivers.canopen.drive import Cia402Drive, UnitsError
from drivers.canopen.network import CanOpenNetwork
from drivers.canopen.settings import (
    CanOpenBatterySettings,
    CanOpenNetworkSettings,
    Cia402DriveSettings,
    Cia402Mode,
    DriveUnits,
    check_node_ids,
)

__all__ = [
    "CanOpenBattery",
    "CanOpenBatterySettings",
    "CanOpenNetwork",
    "CanOpenNetworkSettings",
    "Cia402Drive",
    "Cia402DriveSettings",
    "Cia402Mode",
    "DriveUnits",
    "UnitsError",
    "check_node_ids",
]
