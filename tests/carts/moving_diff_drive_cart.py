"""The differential-drive reference cart with a standing forward command, so ``ladder run`` drives it at once."""

from carts.diff_drive import DiffDriveCart
from ladder import upper_io


class MovingDiffDriveCart(DiffDriveCart):
    linear_velocity_cmd = upper_io(0.5, minimum=-2.0, maximum=2.0, unit="m/s")
