"""The one table of key expressions: every key, its message type(s) and who owns it.

No service spells a key itself: it asks this table (``key("hand/state")``), which puts it under
the configured prefix (default ``grasp/<hand_id>/``).
"""

from __future__ import annotations

from dataclasses import dataclass

from grasp_stabilizer.shared.contracts import msgs

#: Every user a deployment's router knows (one per service, the hardware bridge, the operator's
#: tools). Each key below names which of them may do what with it; the router's access control is
#: generated from this table (:mod:`grasp_stabilizer.shared.runtime.acl`), so the table is the one place least privilege lives.
USERS = ("hand_io", "sim_hand", "bridge", "search_collector", "trainer", "optimizer", "operator", "monitor_relay")
DRIVERS = ("sim_hand", "bridge")  # whoever plays the hand on the raw driver link
CONTROLLERS = ("search_collector", "optimizer")  # who may command the hand through hand-IO


@dataclass(frozen=True)
class KeySpec:
    """A key: its pattern below the prefix, what travels on it, and who may use it how.

    ``owners`` alone may publish it (kind ``pub``) or declare its queryable (kind ``query``);
    ``queriers`` alone may send it queries. Everyone authenticated may subscribe (watching is
    harmless; steering is not). ``reads_only``: a query that only reads (asked twice, it does
    nothing twice): the bus may send it again when nobody answered.
    """

    name: str
    kind: str  # "pub" or "query"
    msg: type[msgs.Message]  # published type, or the request type of a queryable
    reply: type[msgs.Message] | None = None
    owners: tuple[str, ...] = ()
    queriers: tuple[str, ...] = ()
    reads_only: bool = False

    @property
    def owner(self) -> str:
        """Who owns it, for messages: ``sim_hand or bridge``."""
        return " or ".join(self.owners)


TABLE: dict[str, KeySpec] = {
    k.name: k
    for k in [
        KeySpec("hand/raw/sensors", "pub", msgs.RawSensorsMsg, owners=DRIVERS),
        KeySpec("hand/raw/targets", "pub", msgs.TargetsMsg, owners=("hand_io",)),
        KeySpec(
            "hand/raw/info",
            "query",
            msgs.InfoQuery,
            msgs.DriverInfo,
            owners=DRIVERS,
            queriers=("hand_io", "operator"),
            reads_only=True,
        ),
        KeySpec("hand/state", "pub", msgs.HandState, owners=("hand_io",)),
        KeySpec("hand/command", "pub", msgs.Command, owners=CONTROLLERS),
        KeySpec(
            "hand/control",
            "query",
            msgs.ControlRequest,
            msgs.ControlReply,
            owners=("hand_io",),
            queriers=("operator",) + CONTROLLERS,
        ),
        KeySpec("hand/events", "pub", msgs.HandEvent, owners=("hand_io",)),
        KeySpec("hand/reflex", "pub", msgs.ReflexRecord, owners=("hand_io",)),
        KeySpec("sim/control", "query", msgs.SimRequest, msgs.SimReply, owners=("sim_hand",), queriers=("operator",)),
        KeySpec("sim/truth", "pub", msgs.SimTruth, owners=("sim_hand",)),
        KeySpec("arm/plan", "pub", msgs.ArmPlan, owners=DRIVERS),
        KeySpec("collect", "query", msgs.CollectRequest, msgs.CollectReply, owners=("search_collector",), queriers=("operator",)),
        KeySpec("collect/progress", "pub", msgs.Progress, owners=("search_collector",)),
        KeySpec(
            "dataset/list",
            "query",
            msgs.DatasetQuery,
            msgs.DatasetReply,
            owners=("search_collector",),
            queriers=("operator", "trainer", "search_collector"),  # the collector: its BusProbe
            reads_only=True,
        ),
        KeySpec(
            "dataset/get",
            "query",
            msgs.DatasetQuery,
            msgs.DatasetReply,
            owners=("search_collector",),
            queriers=("operator", "trainer"),
            reads_only=True,
        ),
        KeySpec("train", "query", msgs.TrainRequest, msgs.TrainReply, owners=("trainer",), queriers=("operator",)),
        KeySpec(
            "train/finetune",
            "query",
            msgs.FinetuneRequest,
            msgs.FinetuneReply,
            owners=("trainer",),
            queriers=("optimizer", "operator"),
        ),
        KeySpec("train/progress", "pub", msgs.Progress, owners=("trainer",)),
        KeySpec("model/announce", "pub", msgs.ModelAnnouncement, owners=("trainer",)),
        KeySpec(
            "model/get",
            "query",
            msgs.ModelQuery,
            msgs.ModelReply,
            owners=("trainer",),
            queriers=("optimizer", "operator", "trainer"),  # the trainer: its BusProbe
            reads_only=True,
        ),
        KeySpec("optimizer/stats", "pub", msgs.OptimizerStats, owners=("optimizer",)),
        KeySpec("grip/forecast", "pub", msgs.GripForecast, owners=("optimizer",)),
        KeySpec(
            "optimizer/status",
            "query",
            msgs.OptimizerQuery,
            msgs.OptimizerReply,
            owners=("optimizer",),
            queriers=("operator", "optimizer"),  # the optimizer: its BusProbe
            reads_only=True,
        ),
        KeySpec(
            "optimizer/control",
            "query",
            msgs.OptimizerControl,
            msgs.OptimizerReply,
            owners=("optimizer",),
            queriers=("operator",),
        ),
    ]
}

SERVICES = ("sim_hand", "hand_io", "search_collector", "trainer", "optimizer")

#: The liveliness tokens each user may declare: its own, and ``driver`` for whoever plays the hand.
TOKENS: dict[str, tuple[str, ...]] = {
    "hand_io": ("hand_io",),
    "sim_hand": ("sim_hand", "driver"),
    "bridge": ("bridge", "driver"),
    "search_collector": ("search_collector",),
    "trainer": ("trainer",),
    "optimizer": ("optimizer",),
    "operator": (),
    "monitor_relay": ("monitor_relay",),
}


def key(name: str, prefix: str) -> str:
    """The full key expression of ``name`` under ``prefix`` (e.g. ``grasp/hand0/``)."""
    if name not in TABLE:
        raise KeyError(f"unknown key {name!r}; the table knows {', '.join(TABLE)}")
    return prefix.rstrip("/") + "/" + name


def alive_key(service: str, prefix: str) -> str:
    """The liveliness token of a service."""
    return prefix.rstrip("/") + "/alive/" + service
