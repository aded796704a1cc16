"""A trial as the harness deals it to a lane."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Job:
    """One trial to deal to a lane: where its result goes, its condition, seed, number within its
    condition (of ``of``), the settings that override the condition's (fitted ones), a log tag."""

    key: Any
    condition: str
    seed: int
    index: int
    of: int
    settings: dict[str, Any] | None = None
    tag: str = ""
