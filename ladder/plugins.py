"""Finding a cart plugin from a command line: ``package.module:Class`` or ``path/file.py:Class``."""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path

from ladder.cart import CartDefinition
from ladder.errors import LadderError


class PluginError(LadderError):
    """A cart plugin could not be found or loaded; the message says which and why."""


def load_cart_class(target: str) -> type[CartDefinition]:
    """Import ``target`` and return its CartDefinition subclass.

    ``target`` is ``module:Class``, ``path/to/file.py:Class``, or a module alone when it declares
    exactly one cart.
    """
    module_name, _, class_name = target.partition(":")
    if not module_name:
        raise PluginError(f"cart {target!r}: expected module:Class or path/file.py:Class")
    try:
        if module_name.endswith(".py") or "/" in module_name:
            path = Path(module_name)
            if not path.is_file():
                raise PluginError(f"cart {target!r}: no such file {str(path)!r}")
            spec = importlib.util.spec_from_file_location(f"ladder_plugin_{path.stem}", path)
            assert spec is not None and spec.loader is not None
            module = importlib.util.module_from_spec(spec)
            sys.modules[spec.name] = module
            spec.loader.exec_module(module)
        else:
            module = importlib.import_module(module_name)
    except PluginError:
        raise
    except ModuleNotFoundError as error:
        raise PluginError(f"cart {target!r}: cannot import {module_name!r}: {error}") from error
    except LadderError as error:
        raise PluginError(f"cart {target!r}: {error}") from error
    except Exception as error:
        raise PluginError(
            f"cart {target!r}: importing {module_name!r} raised {type(error).__name__}: {error}"
        ) from error
    if class_name:
        cart_class = getattr(module, class_name, None)
        if cart_class is None:
            raise PluginError(f"cart {target!r}: module {module_name!r} has no {class_name!r}")
    else:
        carts = [
            value
            for value in vars(module).values()
            if isinstance(value, type)
            and issubclass(value, CartDefinition)
            and value is not CartDefinition
            and value.__module__ == module.__name__
        ]
        if len(carts) != 1:
            names = ", ".join(c.__name__ for c in carts) or "none"
            raise PluginError(
                f"cart {target!r}: name the class as {module_name}:Class (carts found: {names})"
            )
        cart_class = carts[0]
    if not isinstance(cart_class, type) or not issubclass(cart_class, CartDefinition):
        raise PluginError(f"cart {target!r}: {cart_class!r} is not a CartDefinition subclass")
    return cart_class
