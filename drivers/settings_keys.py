"""The keys of the drivers' settings, as the plugin guide's tables show them.

``python -m drivers.settings_keys canopen`` (or ``modbus``, ``serial``) prints one driver's table
(Markdown), generated from its settings classes (fields, types, defaults, ``RANGES``, the ``doc``
and ``unit`` metadata) so that the guide cannot drift from the code: a test compares the two.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Sequence

from drivers.config import settings_keys_markdown

#: Per driver, the module whose ``KEY_TABLES`` list its settings classes and the config tables
#: that hold them.
DRIVER_MODULES = {
    "canopen": "drivers.canopen.settings",
    "modbus": "drivers.modbus",
    "serial": "drivers.serial.drive",
}


def driver_keys_markdown(driver: str) -> str:
    """The Markdown table of one driver's settings keys."""
    module = importlib.import_module(DRIVER_MODULES[driver])
    return settings_keys_markdown(module.KEY_TABLES)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drivers.settings_keys",
                                     description="print a driver's settings keys (Markdown), as the plugin guide has them")
    parser.add_argument("driver", choices=sorted(DRIVER_MODULES))
    arguments = parser.parse_args(argv)
    print(driver_keys_markdown(arguments.driver), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
