"""Declarative plugin properties: one table per plugin validates ``__init__`` and writes its docs.

Each plugin lists its properties as :class:`Prop` rows; :func:`read_props` reads and validates them
from Mitsuba's ``Properties`` (one-line :class:`~lightslice_mi.errors.LightsliceError` naming the
plugin, the property and the value), and :func:`parameter_table` renders the ``.. pluginparameters::``
table of the plugin's docstring from the same rows, as Mitsuba documents its own integrators.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import mitsuba as mi

from lightslice_mi.errors import LightsliceError

_KIND_NAMES = {int: "|int|", float: "|float|", bool: "|bool|"}


@dataclass(frozen=True)
class Prop:
    """One plugin property: name, type, default, allowed range and its meaning (one or two lines)."""

    name: str
    kind: type
    default: Any
    doc: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False  # low itself is not allowed
    high_open: bool = False  # high itself is not allowed
    #: a value outside the range that means "chosen automatically" (e.g. -1), or None
    auto: Any = None

    def range_text(self) -> str:
        parts = []
        if self.low is not None:
            parts.append(f"{'>' if self.low_open else '>='} {self.low}")
        if self.high is not None:
            parts.append(f"{'<' if self.high_open else '<='} {self.high}")
        text = " and ".join(parts)
        return text if self.auto is None else f"{self.auto} (automatic) or {text}"

    def read(self, props: mi.Properties, plugin: str) -> Any:
        """The property's value from ``props`` (or its default), validated."""
        if self.name not in props:
            return self.default
        value = props[self.name]
        name = self.name
        if self.kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                if isinstance(value, float) and value.is_integer():
                    value = int(value)
                else:
                    raise LightsliceError(f"{plugin}: property '{name}' must be an integer, got {value!r}")
        elif self.kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise LightsliceError(f"{plugin}: property '{name}' must be a number, got {value!r}")
            value = float(value)
            if not math.isfinite(value):
                raise LightsliceError(f"{plugin}: property '{name}' must be a finite number, got {value!r}")
        elif self.kind is bool and not isinstance(value, bool):
            raise LightsliceError(f"{plugin}: property '{name}' must be true or false, got {value!r}")
        low_bad = self.low is not None and (value <= self.low if self.low_open else value < self.low)
        high_bad = self.high is not None and (value >= self.high if self.high_open else value > self.high)
        if (low_bad or high_bad) and value != self.auto:
            raise LightsliceError(f"{plugin}: property '{name}' = {value!r} is out of range "
                                  f"(must be {self.range_text()})")
        return value


def read_props(props: mi.Properties, plugin: str, table: tuple[Prop, ...]) -> dict[str, Any]:
    """Every property of ``table``, read and validated (name -> value)."""
    return {p.name: p.read(props, plugin) for p in table}


def _default_text(p: Prop) -> str:
    if p.kind is bool:
        return "true" if p.default else "false"
    return str(p.default)


def parameter_table(table: tuple[Prop, ...], inherited: str = "") -> str:
    """The ``.. pluginparameters::`` block for ``table`` (indented for a class docstring)."""
    lines = ["    .. pluginparameters::", ""]
    if inherited:
        lines += [f"     * - {inherited}",
                  "       - see :class:`~lightslice_mi.integrators.base.ManyLightsIntegrator`"]
    for p in table:
        doc = p.doc.strip().split("\n")
        lines += [f"     * - {p.name}", f"       - {_KIND_NAMES[p.kind]}", f"       - {doc[0].strip()}"]
        lines += [f"         {d.strip()}" for d in doc[1:]]
        lines[-1] += f" (Default: {_default_text(p)})"
    return "\n".join(lines) + "\n"


def describe(values: dict[str, Any]) -> str:
    """``name = value, ...`` for ``to_string()``."""
    return ", ".join(f"{k} = {v}" for k, v in values.items())
