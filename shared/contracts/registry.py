"""A named registry of plug-in objects (controllers, tasks): one way to register, look up and list."""

from __future__ import annotations

from typing import Callable, Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    """``register(item)`` under ``item.name``; a name taken by another kind of item is an error
    (the same one again is fine: a plug-in module imported twice); ``get`` names the choices."""

    def __init__(self, kind: str, same: Callable[[T, T], bool], order: Callable[[T], object] | None = None):
        self.kind, self._same, self._order = kind, same, order
        self.items: dict[str, T] = {}

    def register(self, item: T) -> T:
        name = getattr(item, "name", "")
        if not name:
            raise ValueError(f"a {self.kind} needs a name")
        old = self.items.get(name)
        if old is not None and not self._same(old, item):
            raise ValueError(f"{self.kind} {name!r} is registered already")
        self.items[name] = item
        return item

    def get(self, name: str) -> T:
        if name not in self.items:
            raise KeyError(f"unknown {self.kind} {name!r}; choose one of {', '.join(self.names())}")
        return self.items[name]

    def names(self) -> tuple[str, ...]:
        if self._order is None:
            return tuple(self.items)
        return tuple(sorted(self.items, key=lambda n: self._order(self.items[n])))  # type: ignore[misc]
