"""Options a plug-in declares for itself: one dataclass per plug-in, each field saying how it appears
on the command line and which values it takes.

    @dataclass
    class MyOptions:
        width: float = option(1.0, "--my-width", help="...", low=0.0)

`workbench.run.cli` turns the fields into arguments (a flag several plug-ins declare with the same
field name, such as `-n`, becomes one argument), and `check_options` validates an instance before
any work, naming the flag in its message. No argparse here: a library user builds the dataclass
directly and gets the same checks.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, ClassVar, Iterator, Protocol

from workbench.core.errors import InputError


class Options(Protocol):
    """A plug-in's options: an instance of a dataclass whose fields are made with `option` / `switch`."""

    __dataclass_fields__: ClassVar[dict[str, dataclasses.Field[Any]]]


class SpecError(InputError):
    """A run spec (options, names, their combination) that cannot give a sensible run."""


@dataclass(frozen=True)
class Flag:
    flags: tuple[str, ...]  # e.g. ("-n", "--num-hypotheses")
    help: str = ""
    type: Callable[[str], Any] | None = None  # argparse type; default: that of the default value
    choices: tuple[Any, ...] | None = None
    low: float | None = None  # inclusive bounds, checked by check_options
    high: float | None = None
    metavar: str | tuple[str, ...] | None = None
    switch: bool = False  # a boolean flag: present means True
    nargs: int | None = None  # values the flag takes (argparse nargs), e.g. 4 for --intrinsics FX FY CX CY: a tuple field
    bounds_text: str | None = None  # what the bounds mean, for the error message

    @property
    def name(self) -> str:
        return self.flags[0]  # "-n" of ("-n", "--num-hypotheses"), as most users type it


def option(default: Any, *flags: str, help: str = "", **kw: Any) -> Any:
    """A dataclass field with its command-line flag (see `Flag`). Typed Any as `dataclasses.field`
    is: the field's annotation gives its type."""
    return dataclasses.field(default=default, metadata={"flag": Flag(tuple(flags), help, **kw)})


def switch(*flags: str, help: str = "") -> Any:
    """A boolean option, False unless the flag is given."""
    return option(False, *flags, help=help, switch=True)


def declared(cls_or_obj: Any) -> Iterator[tuple[dataclasses.Field, Flag]]:
    """The fields of an options dataclass that have a flag."""
    for f in dataclasses.fields(cls_or_obj):
        flag = f.metadata.get("flag")
        if flag is not None:
            yield f, flag


def check_options(obj: Any) -> None:
    """Every declared field within its choices and bounds."""
    for f, flag in declared(obj):
        v = getattr(obj, f.name)
        if v is None or flag.switch:
            continue
        if flag.choices is not None and v not in flag.choices:
            raise SpecError(f"{flag.name} {v}: choose from {', '.join(map(str, flag.choices))}")
        low = flag.low if flag.low is not None else -float("inf")
        high = flag.high if flag.high is not None else float("inf")
        if isinstance(v, (int, float)) and not low <= v <= high:
            raise SpecError(f"{flag.name} {v}: {flag.bounds_text or _bounds(flag)}")


def _bounds(flag: Flag) -> str:
    if flag.low is not None and flag.high is not None:
        return f"{flag.low:g} to {flag.high:g}"
    return f">= {flag.low:g}" if flag.low is not None else f"<= {flag.high:g}"


def sigma_pair(text: str) -> tuple[float, float]:
    """A command line's ROTATION,TRANSLATION pair of sigmas (rad, m per frame), both finite and > 0."""
    import argparse
    import math

    try:
        r, t = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give ROTATION,TRANSLATION (rad, m per frame), e.g. 0.01,0.01") from None
    if not (math.isfinite(r) and math.isfinite(t) and r > 0 and t > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: both sigmas must be finite and > 0")
    return r, t
