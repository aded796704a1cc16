"""The grip forecast (``grip/forecast``): what the model predicts of the grip under the commands
the controller just chose, over the plan's horizon, for the arm's side to act on.

Pure: no bus. The optimizer node calls :meth:`GripForecaster.forecast` after a step's command went
out and publishes the message; the calibration is the model's own: its classifier
(``ModelHeader.grip_classifier``, fitted on the ground truth of the recordings it was trained on:
shared/model/grip.py) where it has one, else the range the holding quantities moved in those
recordings (``ModelHeader.holding_band``).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from grasp_stabilizer.shared.contracts import grip, holding
from grasp_stabilizer.shared.contracts.holding import HoldingLayout
from grasp_stabilizer.shared.contracts.msgs import GripForecast


class GripForecaster:
    """The forecast for one hand's layout (``hand.loadcell_pos_mm``); None from :meth:`for_config`
    where the hand declares none."""

    def __init__(self, layout: HoldingLayout, n_muscles: int, period_s: float, warn_p: float = 0.5):
        self.layout, self.n_m, self.period_s, self.warn_p = layout, int(n_muscles), float(period_s), float(warn_p)
        # per hand and trial ("hand/trial"), the quantities of its last readings: (step, q), newest last
        self._seen: dict[str, deque[tuple[int, np.ndarray]]] = {}

    @classmethod
    def for_config(cls, cfg: Any) -> "GripForecaster | None":
        layout = HoldingLayout.from_config(cfg.hand)
        return (
            None if layout is None else cls(layout, cfg.hand.n_muscles, 1.0 / cfg.control.rate_hz, cfg.optimizer.forecast_warn_p)
        )

    def past_change(self, hand: str, step: int, q_now: np.ndarray, horizon_T: int) -> np.ndarray:
        """The largest change of the quantities from the readings of the last ``horizon_T`` steps
        (grip.past_change, as the classifier was fitted on), and remember this one. ``hand`` names
        the hand and its trial ("hand/trial": a new trial of a hand forgets the last one's); a step
        that does not follow the last (a gap) starts the history again."""
        if hand not in self._seen:
            self._seen = {k: v for k, v in self._seen.items() if k.split("/")[0] != hand.split("/")[0]}  # its older trials
            self._seen[hand] = deque()
        seen = self._seen[hand]
        if seen and seen[-1][0] != step - 1:
            seen.clear()
        past = [q for k, q in seen if step - k <= horizon_T]
        seen.append((step, q_now))
        while len(seen) > horizon_T:
            seen.popleft()
        return np.max(np.abs(q_now - np.array(past)), axis=0) if past else np.zeros_like(q_now)

    def forecast(
        self,
        step: int,
        hand_time_s: float,
        net: Any,
        s_t: Any,
        i_t: Any,
        u_seq: Any,
        s_keep: Any,
        plan: Any = None,
        hand: str = "",
        classifier: Any = None,
    ) -> GripForecast:
        """The forecast from state ``(s_t, i_t)`` under ``u_seq (T, m)`` (and the arm's ``plan``
        window for a motion-aware model), against ``s_keep``'s grip; ``hand``: whose (the history
        of its readings is its own); ``classifier``: one calibrated for the controller over this
        model, in place of the model's own (None: the model's). Called once per controlled step of
        the hand, in order."""
        pred = np.asarray(net.predict(s_t, i_t, u_seq, plan=plan), dtype=np.float64).reshape(-1, len(s_keep))
        quantities = lambda s_rows: self.layout.of_states(s_rows, self.n_m)  # noqa: E731
        q, q_keep, q_now = quantities(pred), quantities(s_keep), quantities(s_t)
        past = self.past_change(hand, step, q_now, len(q))
        dev = q[:, 1:] - q_keep[1:]
        band = net.header.holding_band
        margin = None if band is None else holding.band_margin(dev, band)
        holds = None if margin is None else bool(margin <= 1.0)
        clf = classifier if classifier is not None else net.header.grip_classifier
        amp = grip.plan_amplitude_m(plan, net.header.plan_features)
        feats = np.append(grip.features(q[None], q_now[None], q_keep, past[None])[0], amp)[None]  # ALL_FEATURES
        p_slip = None
        if clf is not None and clf.horizon_T == len(q) and set(clf.features) <= set(grip.ALL_FEATURES):
            p_slip = float(clf.p_slip(grip.select(feats, clf.features))[0])  # the classifier's call
            holds = p_slip < self.warn_p
        return GripForecast(
            step=step,
            hand_time_s=hand_time_s,
            period_s=self.period_s,
            model_version=net.header.version,
            quantities=list(holding.NAMES),
            values=q.ravel().tolist(),
            deviation=dev.ravel().tolist(),
            band=None if band is None else [x for b in band for x in b],
            margin=margin,
            features=feats[0].tolist(),
            p_slip=p_slip,
            holds=holds,
        )
