"""A name -> factory table: how both planner kinds (local and global) are plugged in.

A plug-in is one factory (a callable returning a fresh core) registered under a name, with one
line on what it is (``socnav planners`` lists them); every command, service and the public entry
point (``services.planners``) then finds it by that name. Factories should import heavy
dependencies (torch, weights) lazily, so listing names stays cheap.
"""

from __future__ import annotations

from typing import Any, Callable, Generic, TypeVar

from shared.errors import ConfigError

T = TypeVar("T")


class Registry(Generic[T]):
    """Factories of one kind of core, by name; ``make`` builds a fresh one."""

    def __init__(self, kind: str, option: str = "--planner"):
        self.kind, self.option = kind, option
        self.factories: dict[str, Callable[..., T]] = {}
        self.descriptions: dict[str, str] = {}

    def register(self, name: str, factory: Callable[..., T], description: str = "") -> None:
        """Add (or replace) the factory under ``name``, with one line on what it is."""
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{self.option}: a {self.kind} name must be a non-empty string, got {name!r}")
        self.factories[name] = factory
        self.descriptions.pop(name, None)
        if description:
            self.describe(name, description)

    def describe(self, name: str, description: str) -> None:
        """Set the one line on what the planner registered as ``name`` is (a listing shows it)."""
        self.factory(name)
        if not isinstance(description, str) or not description.strip() or "\n" in description:
            raise ConfigError(f"{self.kind} {name!r}: a description is one non-empty line, got {description!r}")
        self.descriptions[name] = description.strip()

    def description(self, name: str) -> str:
        """The one line on ``name`` ("" when none was given)."""
        self.factory(name)
        return self.descriptions.get(name, "")

    def names(self) -> list[str]:
        return sorted(self.factories)

    def __contains__(self, name: object) -> bool:
        return name in self.factories

    def factory(self, name: str) -> Callable[..., T]:
        """The factory registered as ``name``; an unknown name is a ConfigError naming the option and
        the known names."""
        factory = self.factories.get(name)
        if factory is None:
            raise ConfigError(f"{self.option}: unknown {self.kind} {name!r} (known: {', '.join(self.names())})")
        return factory

    def make(self, name: str, **options: Any) -> T:
        """A fresh core by name (see :meth:`factory` for an unknown one)."""
        return self.factory(name)(**options)
