"""A name -> entry table, one per kind of thing (low-level heads, samplers, methods, ...).

    HEADS = Registry("low-level head")

    @HEADS.register("gcbc")
    class GCBCHead: ...

    HEADS.get("gcbc")      # the class; an unknown name raises a ValueError listing the valid ones
    HEADS.names()          # ("gcbc", ...) in registration order: CLI choices, config checks, tests

Adding an entry is one file plus one registration line (the decorator, and the import of that
file in the package that owns the registry).
"""

from __future__ import annotations

from typing import Any, Callable, Iterator


class Registry:
    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, Any] = {}

    def register(self, name: str) -> Callable[[Any], Any]:
        def add(entry):
            if name in self._entries:
                raise ValueError(f"{self.kind} {name!r} is registered twice")
            self._entries[name] = entry
            return entry

        return add

    def get(self, name: str):
        if name not in self._entries:
            raise ValueError(f"unknown {self.kind} {name!r}; registered: {list(self._entries)}")
        return self._entries[name]

    def names(self) -> tuple[str, ...]:
        return tuple(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)
