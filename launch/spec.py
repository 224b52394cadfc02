"""The command line derived from the settings dataclasses (a small adapter on typer).

Every setting is declared once, as a field with ``comms.spec.opt`` (flag, help, unit, bounds) on
its dataclass. :func:`takes` gives a typer command the options of the fields it names and hands
the command one built, validated settings object instead of loose parameters; scenario files
use the same names (:func:`scenario_keys`); tests enumerate every numeric flag from the same
declarations (:func:`leaves`). A flag's parameter name is its long name with dashes as
underscores (``--max-steps`` -> ``max_steps``).
"""

from __future__ import annotations

import dataclasses
import inspect
import types
import typing
from dataclasses import dataclass
from functools import wraps
from typing import Any, Callable, Optional

import typer

from comms.spec import check_fields


@dataclass(frozen=True)
class Leaf:
    """One declared field reachable from a settings class: where it sits and its flag."""

    path: tuple[str, ...]  # attribute names from the root settings class
    field: dataclasses.Field
    owner: type

    @property
    def meta(self) -> dict:
        return self.field.metadata

    @property
    def flag(self) -> str:
        return self.meta["flag"]

    @property
    def param(self) -> str:
        return self.flag[2:].replace("-", "_")

    @property
    def cli_type(self):
        if self.meta["cli_type"] is not None:
            t = self.meta["cli_type"]
        else:
            t = typing.get_type_hints(self.owner)[self.field.name]
        args = typing.get_args(t)
        if (typing.get_origin(t) in (typing.Union, types.UnionType)) and type(None) in args:
            inner = [a for a in args if a is not type(None)]
            return Optional[inner[0]]
        return t

    @property
    def default(self):
        f = self.field
        value = f.default_factory() if f.default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING \
            else f.default
        if value is not None and self.meta["show"] is not None:
            value = self.meta["show"](value)
        if value is not None and self.meta["cli_type"] is str and not isinstance(value, str):
            value = str(value)
        return value

    @property
    def numeric(self) -> bool:
        """A number on the command line (int or float, optional or not): what nan/inf tests cover."""
        t = self.cli_type
        t = next((a for a in typing.get_args(t) if a is not type(None)), t) if typing.get_args(t) else t
        return t in (int, float)

    def option(self):
        m = self.meta
        names = [f"{self.flag}/{m['secondary']}"] if m["secondary"] else [self.flag]
        if m["short"]:
            names.append(m["short"])
        return typer.Option(self.default, *names, help=m["help"])

    def parse(self, value):
        if value is None:
            return None
        if self.meta["parse"] is not None:
            return self.meta["parse"](value)
        return value


def leaves(cls: type, prefix: tuple[str, ...] = ()) -> list[Leaf]:
    """Every declared field of ``cls`` and of the settings dataclasses it nests, depth first."""
    out: list[Leaf] = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        if "flag" in f.metadata:
            out.append(Leaf(prefix + (f.name,), f, cls))
        elif dataclasses.is_dataclass(t):
            out.extend(leaves(t, prefix + (f.name,)))
    return out


def select(cls: type, include: tuple[str, ...] | None = None, exclude: tuple[str, ...] = ()) -> list[Leaf]:
    """The leaves under the dotted paths in ``include`` (all when None), minus those under ``exclude``."""
    def under(leaf: Leaf, paths) -> bool:
        dotted = ".".join(leaf.path)
        return any(dotted == p or dotted.startswith(p + ".") for p in paths)

    return [lf for lf in leaves(cls) if (include is None or under(lf, include)) and not under(lf, exclude)]


def build(cls: type, values: dict, prefix: tuple[str, ...] = ()) -> Any:
    """An instance of ``cls`` from flag values keyed by parameter name; fields whose flag is not
    among ``values`` keep their defaults. Nested settings are built first, so the first error
    raised is the innermost field's."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if "flag" in f.metadata:
            leaf = Leaf(prefix + (f.name,), f, cls)
            if leaf.param in values:
                kwargs[f.name] = leaf.parse(values[leaf.param])
        elif dataclasses.is_dataclass(hints[f.name]) and f.init:
            kwargs[f.name] = build(hints[f.name], values, prefix + (f.name,))
    obj = cls(**kwargs)
    check_fields(obj)  # the declared bounds hold even for a settings class without its own __post_init__
    return obj


def flags_of(obj) -> dict:
    """The inverse of :func:`build` for the declared fields: parameter name -> flag value (for
    commands that start other commands, e.g. ``run`` starting ``world``)."""
    out = {}
    for leaf in leaves(type(obj)):
        v = obj
        for name in leaf.path:
            v = getattr(v, name)
        if v is not None and leaf.meta["show"] is not None:
            v = leaf.meta["show"](v)
        out[leaf.param] = v
    return out


def scenario_keys(cls: type) -> dict[str, str]:
    """Scenario-file key (the flag without dashes) -> parameter name, for the fields that may be set from a file."""
    return {lf.flag[2:]: lf.param for lf in leaves(cls) if lf.meta["scenario"]}


def takes(cls: type, include: tuple[str, ...] | None = None, exclude: tuple[str, ...] = (), into: str = "s"):
    """Decorator: the command gains the options of ``cls``'s fields under ``include`` and receives,
    as keyword ``into``, the settings built from them (validated by the settings' own
    ``__post_init__``). Outer decorators (scenario files, the web viewer) see the flat parameters."""
    chosen = select(cls, include, exclude)

    def deco(fn: Callable) -> Callable:
        sig = inspect.signature(fn)
        hints = typing.get_type_hints(fn)  # resolved here: typer reads the wrapper's annotations
        own = [p.replace(annotation=hints.get(name, p.annotation)) for name, p in sig.parameters.items() if name != into]
        taken = {p.name for p in own}
        clash = [lf.param for lf in chosen if lf.param in taken]
        if clash:
            raise TypeError(f"{fn.__name__}: parameters {clash} are also declared by {cls.__name__}")
        generated = [inspect.Parameter(lf.param, inspect.Parameter.KEYWORD_ONLY, default=lf.option(),
                                       annotation=lf.cli_type) for lf in chosen]
        params = generated + [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own]  # settings first in --help
        names = {lf.param for lf in chosen}

        @wraps(fn)
        def wrapper(*args, **kwargs):
            values = {k: kwargs.pop(k) for k in list(kwargs) if k in names}
            return fn(*args, **kwargs, **{into: build(cls, values)})

        wrapper.__signature__ = sig.replace(parameters=params, return_annotation=None)
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        return wrapper

    return deco
