"""Serial drives speaking an ODrive-style ASCII protocol, and their simulated peer on a pty.

Inside this package ``import serial`` is pyserial (absolute imports only).
"""
