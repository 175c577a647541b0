"""Reference cart plugins, their configs (``carts/configs``) and their scenarios (``carts/scenarios``).

Carts compose drivers and Ladder loops, and run on the simulated bench (:mod:`bench`) through
their bench configs; they may import ``bench``, ``drivers`` and ``ladder``, and nothing imports
them: the ``ladder`` command finds them by the ``ladder.carts`` entry point.
"""
