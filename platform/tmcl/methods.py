"""The methods of docs/paper-and-code.md §6: each an algorithm family and config overrides, declared by its
family (``tmcl.families``: ``Family.methods``; T-MCL, PETS, CaDM and the other ensemble methods, and one
method of each baseline family). This module is where the rest of the code looks them up.
"""

from __future__ import annotations

from tmcl.families import Method, method

__all__ = ["Method", "all_methods", "built_in", "built_in_names", "get", "method", "register"]

_EXTRA: dict[str, Method] = {}  # methods registered one by one (a plug-in family's, with ``register``)


def register(m: Method) -> Method:
    """Add a method of a registered family one by one (a family can also declare them: ``Family.methods``)."""
    existing = all_methods().get(m.name)
    if existing is not None and existing != m:
        raise ValueError(f"a method named {m.name!r} is registered already")
    _EXTRA[m.name] = m
    return m


def all_methods() -> dict[str, Method]:
    """Every method, by name: the families' own, in the registry's order, then those registered one by
    one (the plug-in families of ``TMCL_FAMILIES`` included)."""
    from tmcl import families

    out: dict[str, Method] = {}
    for f in families.load().values():
        for m in f.methods:
            if m.name in out and out[m.name] != m:
                raise ValueError(f"a method named {m.name!r} is declared by two families")
            out[m.name] = m
    for name, m in _EXTRA.items():
        if out.setdefault(name, m) != m:
            raise ValueError(f"a method named {name!r} is registered already")
    return out


def built_in() -> dict[str, Method]:
    """The built-in families' methods, in order, without importing any plug-in (the command's help, the
    registered sweeps)."""
    from tmcl import families

    return {m.name: m for f in families.built_in().values() for m in f.methods}


def built_in_names() -> tuple[str, ...]:
    return tuple(built_in())


def get(name: str) -> Method:
    from tmcl.errors import ConfigError

    known = all_methods()
    try:
        return known[name]
    except KeyError:
        raise ConfigError(f"unknown method {name!r}: use one of {', '.join(known)}") from None
