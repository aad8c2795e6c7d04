"""The methods of docs/paper-and-code.md §6: each an algorithm family and config overrides, declared by its
family (``tmcl.families``: ``Family.methods``; T-MCL, PETS, CaDM and the other ensemble methods, and one
method of each baseline family). This module is where the rest of the code looks them up.
"""

from __future__ import annotations

from tmcl.families import Method, method

__all__ = ["Method", "all_methods", "built_in", "built_in_names", "get", "method"]


def all_methods() -> dict[str, Method]:
    """Every method, by name: the families' own (``Family.methods``), in the registry's order, the plug-in
    families of ``TMCL_FAMILIES`` included; a name two families declare is refused."""
    from tmcl import families

    out: dict[str, Method] = {}
    for f in families.load().values():
        for m in f.methods:
            if m.name in out and out[m.name] != m:
                raise ValueError(f"a method named {m.name!r} is declared by two families")
            out[m.name] = m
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
