"""Name -> plug-in tables for the three kinds of extension: dataset formats, front ends, back ends.

Each kind has one `Registry` (in `workbench.datasets`, `workbench.frontends`, `workbench.backend`);
the CLI's choices come from them, and an unknown name is an error that lists the known ones.
An extension is a module that calls `REGISTRY.register(...)` when imported: pass it to the CLI
with `--plugin MODULE`, or install it with an entry point in the group `workbench.<kind>s`
(e.g. `workbench.backends`), which is loaded the first time the registry is read.
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Callable, Generic, Iterator, TypeVar

from workbench.core.errors import WorkbenchError

log = logging.getLogger("workbench.core.registry")

E = TypeVar("E")


class UnknownName(WorkbenchError, KeyError):
    def __str__(self) -> str:  # KeyError would print the message quoted
        return str(self.args[0])


@dataclass
class Registry(Generic[E]):
    kind: str  # "dataset format", "front end", "back end": for messages
    group: str  # entry-point group
    builtins: tuple[str, ...] = ()  # modules that register the built-in entries when imported
    _entries: dict[str, E] = field(default_factory=dict)
    _loaded: bool = False

    def register(self, name: str, entry: E, replace: bool = False) -> E:
        if name in self._entries and not replace:
            raise ValueError(f"{self.kind} {name!r} is registered already (pass replace=True to override it)")
        self._entries[name] = entry
        return entry

    def unregister(self, name: str) -> None:
        self._entries.pop(name, None)

    def _load_entry_points(self) -> None:
        if self._loaded:
            return
        self._loaded = True
        for m in self.builtins:
            importlib.import_module(m)
        for ep in entry_points(group=self.group):
            try:
                ep.load()  # the module registers itself
            except Exception as exc:  # a broken plug-in must not take the built-ins down
                log.error("could not load %s plug-in %s (%s: %s)", self.kind, ep.value, type(exc).__name__, exc)

    def get(self, name: str) -> E:
        self._load_entry_points()
        if name not in self._entries:
            raise UnknownName(f"unknown {self.kind} {name!r}; known: {', '.join(self._entries)}")
        return self._entries[name]

    def names(self) -> list[str]:
        self._load_entry_points()
        return list(self._entries)

    def items(self) -> Iterator[tuple[str, E]]:
        self._load_entry_points()
        return iter(list(self._entries.items()))

    def __contains__(self, name: str) -> bool:
        self._load_entry_points()
        return name in self._entries


def load_plugins(modules: list[str] | None) -> None:
    """Import extension modules named on the command line (`--plugin MODULE`)."""
    for m in modules or []:
        try:
            importlib.import_module(m)
        except ImportError as exc:
            raise WorkbenchError(f"--plugin {m}: cannot import it ({exc}); is it on PYTHONPATH or installed?") from None


def lazy(module: str, attr: str) -> Callable[..., Any]:
    """A factory that imports its module only when called (built-ins must not import torch or
    gtsam just to list their names)."""

    def call(*args, **kwargs):
        return getattr(importlib.import_module(module), attr)(*args, **kwargs)

    call.__qualname__ = f"{module}.{attr}"
    return call
