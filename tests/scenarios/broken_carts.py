"""A deliberately broken cart: the differential-drive cart with its loss handling taken out.

Its Control loop never counts a drive as lost, so it goes on commanding the wheel that is left
when the other drive is lost. The heartbeat scenario (carts/scenarios) must fail on it.
"""

from __future__ import annotations

from carts.diff_drive import DiffDriveCart
from ladder import upper_io, use_ladder_logic


class CartWithoutLossHandling(DiffDriveCart):
    """DiffDriveCart whose Control loop ignores lost drives."""

    @use_ladder_logic(interval_ms=20)
    class Control(DiffDriveCart.Control):
        def lost_drives(self, drives):
            return []


class CartLeavingDrivesOn(DiffDriveCart):
    """DiffDriveCart whose shutdown() closes the bus but leaves both drives enabled at speed."""

    def shutdown(self) -> None:
        network = getattr(self, "network", None)
        if network is not None:
            network.close()


class CartWithTooWideSpeedCommand(DiffDriveCart):
    """DiffDriveCart whose speed command field takes up to 3 m/s (its range was widened)."""

    linear_velocity_cmd = upper_io(0.0, minimum=-2.0, maximum=3.0, unit="m/s")


class CartWhoseControlDoesNotResume(DiffDriveCart):
    """DiffDriveCart whose Control loop ends on its first exception (resume=False)."""

    @use_ladder_logic(interval_ms=20, resume=False)
    class Control(DiffDriveCart.Control):
        pass
