"""Drivers for motor drives and batteries, each protocol beside its simulated peer.

``drivers`` knows nothing of the Ladder runtime, the bench or carts, and imports none of them: a
cart composes drivers and calls them from its loops. Every drive implements
:class:`drivers.base.Drive`, every battery :class:`drivers.base.Battery`. ``drivers.testing`` is
the test support plugin authors use (a 50 Hz loop over a drive, the check that no tick waited).
"""
