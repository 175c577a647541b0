"""The Modbus VFD reference cart with a standing speed command, so ``ladder run`` drives it at once."""

from carts.modbus_vfd import ModbusVfdCart
from ladder import upper_io


class MovingVfdCart(ModbusVfdCart):
    speed_cmd = upper_io(0.5, minimum=-2.0, maximum=2.0, unit="m/s")
