"""The one table of key expressions: every key, its message type(s) and who owns it.

No service spells a key itself: it asks this table (``key("hand/state")``), which puts it under
the configured prefix (default ``grasp/<hand_id>/``).
"""

from __future__ import annotations

from dataclasses import dataclass

from shared import msgs


@dataclass(frozen=True)
class KeySpec:
    """A key: its pattern below the prefix, what travels on it, and how."""

    name: str
    kind: str  # "pub" or "query"
    msg: type[msgs.Message]  # published type, or the request type of a queryable
    reply: type[msgs.Message] | None = None
    owner: str = ""


TABLE: dict[str, KeySpec] = {
    k.name: k
    for k in [
        KeySpec("hand/raw/sensors", "pub", msgs.RawSensorsMsg, owner="sim_hand (or a hardware bridge)"),
        KeySpec("hand/raw/targets", "pub", msgs.TargetsMsg, owner="hand_io"),
        KeySpec("hand/raw/info", "query", msgs.InfoQuery, msgs.DriverInfo, owner="sim_hand (or a hardware bridge)"),
        KeySpec("hand/state", "pub", msgs.HandState, owner="hand_io"),
        KeySpec("hand/command", "pub", msgs.Command, owner="controllers"),
        KeySpec("hand/control", "query", msgs.ControlRequest, msgs.ControlReply, owner="hand_io"),
        KeySpec("hand/events", "pub", msgs.HandEvent, owner="hand_io"),
        KeySpec("sim/control", "query", msgs.SimRequest, msgs.SimReply, owner="sim_hand"),
        KeySpec("sim/truth", "pub", msgs.SimTruth, owner="sim_hand"),
        KeySpec("collect", "query", msgs.CollectRequest, msgs.CollectReply, owner="search_collector"),
        KeySpec("collect/progress", "pub", msgs.Progress, owner="search_collector"),
        KeySpec("dataset/list", "query", msgs.DatasetQuery, msgs.DatasetReply, owner="search_collector"),
        KeySpec("dataset/get", "query", msgs.DatasetQuery, msgs.DatasetReply, owner="search_collector"),
        KeySpec("train", "query", msgs.TrainRequest, msgs.TrainReply, owner="trainer"),
        KeySpec("train/progress", "pub", msgs.Progress, owner="trainer"),
        KeySpec("model/announce", "pub", msgs.ModelAnnouncement, owner="trainer"),
        KeySpec("model/get", "query", msgs.ModelQuery, msgs.ModelReply, owner="trainer"),
        KeySpec("optimizer/stats", "pub", msgs.OptimizerStats, owner="optimizer"),
        KeySpec("optimizer/status", "query", msgs.OptimizerQuery, msgs.OptimizerReply, owner="optimizer"),
        KeySpec("optimizer/control", "query", msgs.OptimizerControl, msgs.OptimizerReply, owner="optimizer"),
    ]
}

SERVICES = ("sim_hand", "hand_io", "search_collector", "trainer", "optimizer")


def key(name: str, prefix: str) -> str:
    """The full key expression of ``name`` under ``prefix`` (e.g. ``grasp/hand0/``)."""
    if name not in TABLE:
        raise KeyError(f"unknown key {name!r}; the table knows {', '.join(TABLE)}")
    return prefix.rstrip("/") + "/" + name


def alive_key(service: str, prefix: str) -> str:
    """The liveliness token of a service."""
    return prefix.rstrip("/") + "/alive/" + service
