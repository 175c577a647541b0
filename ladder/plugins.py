"""Finding a cart plugin from a command line: ``package.module:Class``, ``path/file.py:Class``, or
a short name (``diff_drive``) that an installed package registered.

Packages register what the command can name through entry points in their ``pyproject.toml``,
so the runtime imports no cart or driver by name of its own: ``ladder.carts`` (short name ->
``module:Class``), ``ladder.simulators`` (``ladder sim KIND`` -> a ``main(argv)``) and
``ladder.bench`` (``peers`` -> the module that starts a bench config's simulated peers) and
``ladder.recorders`` (a name -> a recorder factory that ``--record`` starts, see
:mod:`ladder.recording`).

A ``path/file.py:Class`` plugin is imported with its folder first on ``sys.path``, as
``python path/file.py`` would run it, so it can import the modules beside it.

Also: the configs shipped beside a cart's module, ``configs/<module>.<variant>.toml`` in the
module's folder (``carts/configs/diff_drive.bench.toml``; for ``~/mycart/my_cart.py:MyCart``,
``~/mycart/configs/my_cart.bench.toml``), the ``[loops]`` table of a config, which overrides
loop parameters where a deployment needs another interval than the cart declares, and its
``[fields]`` table, which sets upper IO fields' ``stale_after_ms``.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.util
import sys
from importlib.metadata import EntryPoint, entry_points
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ladder.cart import CartDefinition, discover_loops
from ladder.configfile import key_text
from ladder.errors import DeclarationError, LadderError
from ladder.fields import FieldKind, check_stale_after_ms, fields_of, short_repr
from ladder.parameters import PARAMETERS_ATTRIBUTE, LoopParameters, use_ladder_logic

CART_GROUP = "ladder.carts"
SIMULATOR_GROUP = "ladder.simulators"
BENCH_GROUP = "ladder.bench"
RECORDER_GROUP = "ladder.recorders"
#: Loop parameters a config's ``[loops.<Loop>]`` table may override.
OVERRIDABLE_PARAMETERS = ("interval_ms", "resume_retry_delay", "timeout_interval", "overrun", "realtime")


class PluginError(LadderError):
    """A cart plugin could not be found or loaded; the message says which and why."""


def load_cart_class(target: str) -> type[CartDefinition]:
    """Import ``target`` and return its CartDefinition subclass.

    ``target`` is a short name registered in the ``ladder.carts`` entry point group,
    ``module:Class``, ``path/to/file.py:Class``, or a module alone when it declares exactly one
    cart. A bare name that is neither a short name nor an importable module is an error listing
    the short names, with the closest as a suggestion.
    """
    short_names = registered(CART_GROUP)
    if target in short_names:
        target = short_names[target].value
    module_name, _, class_name = target.partition(":")
    if not module_name:
        raise PluginError(f"cart {target!r}: expected module:Class or path/file.py:Class")
    try:
        if module_name.endswith(".py") or "/" in module_name:
            path = Path(module_name)
            if not path.is_file():
                raise PluginError(f"cart {target!r}: no such file {str(path)!r}")
            _put_first_on_path(path.resolve().parent)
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
        if error.name == module_name and not class_name and "." not in module_name:
            raise PluginError(unknown_cart_message(target, sorted(short_names))) from None
        raise PluginError(f"cart {target!r}: cannot import {module_name!r}: {error}") from error
    except LadderError as error:
        raise PluginError(f"cart {target!r}: {error}") from error
    except (Exception, SystemExit, KeyboardInterrupt) as error:  # a sys.exit() or an interrupt raised
        # at import is the plugin's error too (a real Ctrl-C during an import says so the same way)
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


def unknown_cart_message(name: str, known: list[str]) -> str:
    """``name`` is no cart: the known short names, and the closest of them when one is close."""
    message = (f"cart {name!r}: no cart of that name (known: {', '.join(known) or 'none'}; "
               "or give module:Class or path/file.py:Class)")
    close = difflib.get_close_matches(name, known, n=1)
    if close:
        message += f"; did you mean {close[0]!r}?"
    return message


def _put_first_on_path(folder: Path) -> None:
    """Put ``folder`` first on ``sys.path`` (moving it there when it is further down)."""
    entry = str(folder)
    if sys.path[:1] == [entry]:
        return
    while entry in sys.path:
        sys.path.remove(entry)
    sys.path.insert(0, entry)


def registered(group: str) -> dict[str, EntryPoint]:
    """The entry points installed packages registered in ``group``, by name."""
    return {entry.name: entry for entry in entry_points(group=group)}


def load_registered(group: str, name: str, what: str) -> Any:
    """Load entry point ``name`` of ``group``; a :class:`PluginError` saying what is missing."""
    entry = registered(group).get(name)
    if entry is None:
        known = ", ".join(sorted(registered(group))) or "none"
        raise PluginError(f"{what}: no {name!r} registered in entry point group {group!r} (registered: {known})")
    try:
        return entry.load()
    except (Exception, SystemExit, KeyboardInterrupt) as error:
        raise PluginError(f"{what}: loading {entry.value!r} raised {type(error).__name__}: {error}") from error


def _module_file(cart_class: type) -> Path | None:
    file = getattr(sys.modules.get(cart_class.__module__), "__file__", None)
    return None if file is None else Path(file)


def packaged_configs(cart_class: type) -> dict[str, Path]:
    """The configs shipped beside a cart's module: variant ("bench", "real", ...) -> path.

    They are ``configs/<stem>.<variant>.toml`` in the folder of the module that defines the
    cart, ``<stem>`` being the module's file name without ``.py``.
    """
    file = _module_file(cart_class)
    if file is None:
        return {}
    stem = file.stem
    folder = file.parent / "configs"
    return {
        path.name[len(stem) + 1 : -len(".toml")]: path
        for path in sorted(folder.glob(f"{stem}.*.toml"))
    }


def config_search_path(cart_class: type, variant: str = "*") -> str:
    """Where :func:`packaged_configs` looks for a cart's ``variant`` config, for messages."""
    file = _module_file(cart_class)
    if file is None:
        return f"no folder: module {cart_class.__module__!r} has no file"
    return str(file.parent / "configs" / f"{file.stem}.{variant}.toml")


def apply_loop_overrides(
    cart_class: type[CartDefinition], overrides: Mapping[str, Any] | None, source: str
) -> type[CartDefinition]:
    """``cart_class``, or a subclass whose loops take the ``[loops]`` table's parameters.

    ``overrides`` maps a loop's class name to parameters (``interval_ms``, ...). An unknown loop
    or parameter, or a bad value, is a :class:`PluginError` naming ``source``, loop and value.
    """
    if not overrides:
        return cart_class
    if not isinstance(overrides, Mapping):
        raise PluginError(f"{source}: loops: expected a table of [loops.<Loop>] tables, got {short_repr(overrides)}")
    loops = {loop_class.__name__: (loop_class, parameters) for loop_class, parameters in discover_loops(cart_class)}
    replaced: dict[str, Any] = {}
    for loop_name, changes in overrides.items():
        where = f"{source}: loops.{key_text(loop_name)}"
        if loop_name not in loops:
            raise PluginError(f"{where}: cart {cart_class.__name__} has no loop {short_repr(loop_name)} "
                              f"(loops: {', '.join(loops)})")
        if not isinstance(changes, Mapping):
            raise PluginError(f"{where}: expected a table of loop parameters, got {short_repr(changes)}")
        unknown = sorted(set(changes) - set(OVERRIDABLE_PARAMETERS))
        if unknown:
            raise PluginError(f"{where}: {key_text(unknown[0])}: not an overridable loop parameter "
                              f"(overridable: {', '.join(OVERRIDABLE_PARAMETERS)})")
        loop_class, parameters = loops[loop_name]
        arguments = {name: getattr(parameters, name) for name in LoopParameters.__dataclass_fields__}
        arguments.update(changes)
        attribute = next(
            name for klass in cart_class.__mro__ for name, value in vars(klass).items() if value is loop_class
        )
        derived = type(loop_class.__name__, (loop_class,), {"__qualname__": loop_class.__qualname__,
                                                            "__module__": loop_class.__module__})
        try:
            use_ladder_logic(**arguments)(derived)
        except DeclarationError as error:
            if error.parameter is None:
                raise PluginError(f"{where}: {error}") from None
            raise PluginError(f"{where}: {key_text(error.parameter)}: {error.problem} "
                              f"(cart {cart_class.__name__}, loop {loop_name})") from None
        replaced[attribute] = derived
    overridden = type(cart_class.__name__, (cart_class,), {
        "__qualname__": cart_class.__qualname__, "__module__": cart_class.__module__, **replaced,
    })
    assert all(PARAMETERS_ATTRIBUTE in vars(loop) for loop in replaced.values())
    return overridden


#: Field settings a config's ``[fields.<field>]`` table may set.
FIELD_SETTINGS = ("stale_after_ms",)


def apply_field_overrides(
    cart_class: type[CartDefinition], overrides: Mapping[str, Any] | None, source: str
) -> type[CartDefinition]:
    """``cart_class``, or a subclass whose upper IO fields take the ``[fields]`` table's settings.

    ``overrides`` maps a field's name to settings (``stale_after_ms``). An unknown field or
    setting, a field that is not upper IO, or a bad value is a :class:`PluginError` naming
    ``source``, the field, the setting and the value.
    """
    if not overrides:
        return cart_class
    if not isinstance(overrides, Mapping):
        raise PluginError(f"{source}: fields: expected a table of [fields.<field>] tables, got {short_repr(overrides)}")
    declared = {field.name: field for field in fields_of(cart_class)}
    upper = [name for name, field in declared.items() if field.kind is FieldKind.UPPER_IO]
    replaced: dict[str, Any] = {}
    for field_name, changes in overrides.items():
        where = f"{source}: fields.{key_text(field_name)}"
        field = declared.get(field_name)
        if field is None:
            raise PluginError(f"{where}: cart {cart_class.__name__} has no field {short_repr(field_name)} "
                              f"(upper_io: {', '.join(upper) or 'none'})")
        if not isinstance(changes, Mapping):
            raise PluginError(f"{where}: expected a table of field settings, got {short_repr(changes)}")
        unknown = sorted(set(changes) - set(FIELD_SETTINGS), key=str)
        if unknown:
            raise PluginError(f"{where}: {key_text(unknown[0])}: not a field setting a config may set "
                              f"(settable: {', '.join(FIELD_SETTINGS)})")
        if "stale_after_ms" not in changes:
            continue
        if field.kind is not FieldKind.UPPER_IO:
            raise PluginError(f"{where}: stale_after_ms: {field_name} is {field.kind.value}; only upper_io "
                              f"fields go stale (upper_io: {', '.join(upper) or 'none'})")
        try:
            stale_after_ms = check_stale_after_ms(changes["stale_after_ms"])
        except ValueError as error:
            raise PluginError(f"{where}: stale_after_ms: {error}") from None
        replaced[field_name] = field.with_stale_after_ms(stale_after_ms)
    if not replaced:
        return cart_class
    return type(cart_class.__name__, (cart_class,), {
        "__qualname__": cart_class.__qualname__, "__module__": cart_class.__module__, **replaced,
    })
