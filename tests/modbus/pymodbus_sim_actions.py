"""Custom actions for pymodbus's own simulator (loaded with --custom_actions_module).

The server, datastore, access checks and exception answers are pymodbus's; this only makes the
"actual speed" and "status" registers follow the written control word and setpoint when read,
unless the "stall" register holds a non-zero value (the drive stops following).
Layout: as ``DriveRegisterMap()``'s defaults (control 0, setpoint 1 int16, actual 10-11 int32
high word first in 0.01 rpm, status 12, fault code 13) plus a stall flag at 20.
"""


def follow(registers, inx, control=0, setpoint=1, actual=10, status=12, stall=20, **_parameters):
    enabled = registers[control].value & 1
    raw = registers[setpoint].value
    rpm = raw - 0x10000 if raw & 0x8000 else raw
    if not enabled or registers[stall].value:
        rpm = 0
    counts = (rpm * 100) & 0xFFFFFFFF
    registers[actual].value = counts >> 16  # high word first (big word order)
    registers[actual + 1].value = counts & 0xFFFF
    registers[status].value = 1 if enabled else 0


custom_actions_dict = {"follow": follow}
