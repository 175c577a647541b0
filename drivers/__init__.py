"""Drivers for motor drives and batteries, each protocol beside its simulated peer.

``drivers`` knows nothing of the Ladder runtime: a cart composes drivers and calls them from its
loops. Every drive implements :class:`drivers.base.Drive`, every battery
:class:`drivers.base.Battery`.
"""
