"""Checks of configuration values: each a predicate and the text that says what the value must
be (``[section] key = value: must be TEXT``). Shared by ``piezolin.config`` and the profiles'
``[device]`` keys; and ``cpu_refusal``, the CPU check that ``[daemon] cpu`` and ``piezolin
plant --cpu`` share (it asks the system which CPUs this process may use)."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any

#: A value's check and what it must be.
Check = tuple[Callable[[Any], bool], str]


def num(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False, inf_ok: bool = False) -> Check:
    """A number in ``[lo, hi]`` (ends open as asked; no NaN, no infinity unless ``inf_ok``)."""

    def ok(v: Any) -> bool:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return False
        if math.isnan(v) or (math.isinf(v) and not inf_ok):
            return False
        return (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)

    text = f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}" + (
        " (inf allowed)" if inf_ok else "")
    return ok, text


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


STR: Check = (lambda v: isinstance(v, str) and v != "", "a non-empty string")
NUMBER: Check = (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isnan(v), "a number")
BOOL: Check = (lambda v: isinstance(v, bool), "true or false")
NODE_ID: Check = (lambda v: _is_int(v) and 1 <= v <= 127, "an integer in [1, 127]")
INT: Check = (_is_int, "an integer")
TABLE: Check = (lambda v: isinstance(v, dict), "a table, e.g. { channel = 1 }")


def one_of(*names: str) -> Check:
    """One of ``names``."""
    return (lambda v: v in names, " or ".join(names) if len(names) < 3 else ", ".join(names[:-1]) + " or " + names[-1])


def cpu_refusal(cpu: int) -> str | None:
    """Why this process cannot be pinned to ``cpu`` (None if it can): the CPUs it may run on."""
    allowed = sorted(os.sched_getaffinity(0))
    if cpu in allowed:
        return None
    return f"not a CPU this process may run on (allowed: {', '.join(map(str, allowed))})"
