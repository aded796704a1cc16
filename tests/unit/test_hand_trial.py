"""A real hand's stabilized run (``SystemClient.hand_trial``) has exactly the steps it asked for,
even when a state's callback still running as the subscription is undeclared lands after the
run has ended (found under load: a run of 201 steps reported 202)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from grasp_stabilizer.apps.system.client import SystemClient
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.msgs import HandState

CFG = build_config()


def _state(k: int) -> HandState:
    h = CFG.hand
    return HandState(
        step=k,
        hand_time_s=k / 50.0,
        s=[0.1] * h.contact_dim,
        i=[0.0] * (2 * h.n_muscles),
        u_applied=[0.0] * h.n_muscles,
        mode="stabilize",
        controller="optimizer",
    )


class LateClient:
    """Stands in for the client: its bus delivers ``steps`` states when stabilizing starts; the
    state callback in flight at undeclare lands at the next moment the run's code reads the
    client (the worst moment: after the run took its rows)."""

    def __init__(self, steps: int):
        self.steps, self.on_state, self.pending = steps, None, False
        self.bus = SimpleNamespace(subscribe=self._subscribe)

    @property
    def cfg(self):
        if self.pending:  # a Zenoh thread gets the GIL here and delivers the state it was holding
            self.pending = False
            self.on_state(_state(self.steps))
        return CFG

    def _subscribe(self, key, cb):
        if key == "hand/state":
            self.on_state = cb
        return SimpleNamespace(undeclare=lambda: setattr(self, "pending", key == "hand/state" or self.pending))

    def control(self, op, **kw):
        if op == "set_mode" and kw.get("mode") == "stabilize":
            for k in range(self.steps):
                self.on_state(_state(k))
        return SimpleNamespace(s_keep=[0.1] * CFG.hand.contact_dim, counters={}, driver_error="")


def test_a_state_landing_as_the_run_ends_is_not_counted():
    client = LateClient(steps=20)
    tr = SystemClient.hand_trial(client, 20)  # type: ignore[arg-type]
    assert not client.pending  # the late state did land during the run's figures
    assert tr.steps == list(range(20)) and len(tr.l_eval) == 20 and np.all(np.isfinite(tr.l_eval))
