"""``CartDefinition``: the base of a cart plugin, and discovery of its loops."""

from __future__ import annotations

import types
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from ladder.errors import DeclarationError
from ladder.fields import IOField, fields_of
from ladder.parameters import PARAMETERS_ATTRIBUTE, LoopParameters, check_declared_parameters, check_loop_class

if TYPE_CHECKING:
    from ladder.logic import LadderLogic
    from ladder.toasts import Toast, Toasts


class CartDefinition:
    """Base class of a cart plugin.

    Declare IO fields with ``upper_io`` / ``lower_io`` / ``monitor``, connect to hardware in
    ``init()``, leave it safe in ``shutdown()``, and declare loops as nested ``LadderLogic``
    subclasses decorated with ``use_ladder_logic``. The host sets ``self.config`` (a read-only
    mapping) before ``init()``.
    """

    config: Mapping[str, Any] = types.MappingProxyType({})
    _ladder_toasts: Toasts | None = None

    def init(self) -> None:
        """Connect to the hardware. Called once by the host before any loop starts."""

    def shutdown(self) -> None:
        """Leave the hardware safe. Called once on stop, also after a failed ``init()``."""

    def on_stale(self, field_name: str, last_value: Any) -> None:
        """An upper IO field declared with ``stale_after_ms`` went stale: no write came for that
        long, so the host has set it to its default (``last_value`` is the last value written).

        Called once per going-stale, before the next tick of whichever loop comes first, on that
        loop's thread (keep it short); the next write lifts the stale state. An exception here is
        logged and toasted, and the loops run on. The default does nothing more than the toast.
        """

    def diagnostics(self) -> Mapping[str, Mapping[str, Any]]:
        """Health of the cart's devices for dashboards and metrics: device name -> values.

        A drive's values should include ``"state"``; numbers are exported as gauges. Values may
        be described for people (``{"value": 0x0637, "text": "operation enabled"}``, a
        ``"summary"`` list of the keys that matter): see ``ladder.dashboard.snapshot``. The
        default has no devices. Called off the loop threads, so it should only read.
        """
        return {}

    def toast(self, text: str, *, level: str = "info") -> Toast | None:
        """Post a toast from the cart to the host's subscribers and dashboard."""
        toasts = self._ladder_toasts
        if toasts is None:
            return None
        return toasts.post(text, None, level=level)

    @classmethod
    def io_fields(cls) -> list[IOField[Any]]:
        """The cart's declared IO fields, in declaration order."""
        return fields_of(cls)


def discover_loops(cart_class: type) -> list[tuple[type[LadderLogic[Any]], LoopParameters]]:
    """The loops a cart declares, in declaration order (the seed's ``createLadders()``).

    Raises :class:`DeclarationError` naming the cart, the loop and what is wrong.
    """
    if not isinstance(cart_class, type) or not issubclass(cart_class, CartDefinition):
        raise DeclarationError(f"{cart_class!r} is not a CartDefinition subclass")
    found: dict[str, type[LadderLogic[Any]]] = {}
    for klass in reversed(cart_class.__mro__):
        for attribute, value in vars(klass).items():
            if isinstance(value, type) and PARAMETERS_ATTRIBUTE in vars(value):
                found.pop(attribute, None)
                found[attribute] = value
    loops = []
    for attribute, loop_class in found.items():
        where = f"cart {cart_class.__name__}, loop {attribute}"
        check_loop_class(loop_class, where)
        loops.append((loop_class, check_declared_parameters(vars(loop_class)[PARAMETERS_ATTRIBUTE], where)))
    names = [loop_class.__name__ for loop_class, _ in loops]
    for name in names:
        if names.count(name) > 1:
            raise DeclarationError(
                f"cart {cart_class.__name__}: two loops are named {name!r}; statistics are keyed "
                "by loop class name, so give them different names"
            )
    return loops


def build_cart(cart_class: type, config: Mapping[str, Any] | None, toasts: Toasts) -> Any:
    """An instance of ``cart_class`` with its config and toast channel set, before ``__init__``."""
    if config is not None and not isinstance(config, Mapping):
        raise DeclarationError(
            f"cart {cart_class.__name__}: config must be a mapping or None, got {type(config).__name__}"
        )
    cart = cart_class.__new__(cart_class)
    cart.config = types.MappingProxyType(dict(config or {}))
    cart._ladder_toasts = toasts
    cart.__init__()
    return cart
