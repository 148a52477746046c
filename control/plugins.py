"""Plug-in points: parts found by name, by ``MODULE:FACTORY``, or by an installed package's entry point.

One loader for every kind of part (rigs, plants): a name from the built-in
registry, else ``package.module:factory`` imported as it is written, else a
name an installed package registered under the entry point group (for
example ``tdcr.plants``). docs/extending.md shows each with an example.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from importlib.metadata import entry_points

from tdcr.control.exceptions import InputError

__all__ = ["load_factory", "registered_names"]


def registered_names(builtins: dict, group: str) -> list[str]:
    """Built-in names and the names installed packages registered under ``group``.

    Parameters
    ----------
    builtins : dict
        ``{name: factory or "module:attr"}``.
    group : str
        Entry point group, e.g. ``tdcr.plants``.

    Returns
    -------
    list of str
    """
    return sorted(set(builtins) | {ep.name for ep in entry_points(group=group)})


def load_factory(spec: str, builtins: dict, group: str, what: str) -> Callable:
    """The factory a name or ``MODULE:FACTORY`` stands for.

    Parameters
    ----------
    spec : str
        A built-in name, an entry point name in ``group``, or ``MODULE:FACTORY``.
    builtins : dict
        ``{name: factory or "module:attr"}`` (strings are imported lazily).
    group : str
        Entry point group searched after the built-ins.
    what : str
        The option named in errors (e.g. ``--plant``).

    Returns
    -------
    callable

    Raises
    ------
    InputError
        Unknown name, a module that does not import, or an attribute that is missing or not callable.
    """
    target = builtins.get(spec)
    if target is None and ":" not in spec:
        eps = [ep for ep in entry_points(group=group) if ep.name == spec]
        if not eps:
            raise InputError(f"{what} {spec!r}: not a known name ({', '.join(registered_names(builtins, group))}) "
                             "and not MODULE:FACTORY")
        try:
            target = eps[0].load()
        except Exception as e:  # a broken plug-in must not take the CLI down with a traceback
            raise InputError(f"{what} {spec!r}: its entry point {eps[0].value} failed to load: {e}") from None
    if target is None:
        target = spec
    if isinstance(target, str):
        mod_name, _, attr = target.partition(":")
        if not mod_name or not attr:
            raise InputError(f"{what} {spec!r}: expected MODULE:FACTORY")
        try:
            mod = importlib.import_module(mod_name)
        except Exception as e:
            raise InputError(f"{what} {spec!r}: cannot import {mod_name}: {e}") from None
        try:
            target = getattr(mod, attr)
        except AttributeError:
            raise InputError(f"{what} {spec!r}: module {mod_name} has no {attr!r}") from None
    if not callable(target):
        raise InputError(f"{what} {spec!r}: {target!r} is not callable")
    return target
