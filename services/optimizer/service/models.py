"""Where each served hand's models come from, and how they arrive: fetched from the trainer on
announcement (or when asked), validated and folded once, handed to every hand that takes them;
a hand whose own trainer comes up takes its models from there from then on."""

from __future__ import annotations

import logging
import threading
from typing import Any

from grasp_stabilizer.services.optimizer.service.hands import ServedHand
from grasp_stabilizer.shared.contracts import controllers
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.msgs import ModelQuery
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork, ModelFormatError
from grasp_stabilizer.shared.runtime.bus import BusError

log = logging.getLogger("grasp.optimizer")


class ModelSource:
    """The optimizer's model supply for its hands (shares the node's lock ``cv``)."""

    def __init__(self, bus: Any, cfg: Config, hands: dict[str, ServedHand], home: str, cv: threading.Condition, mon: Any):
        self.bus, self.cfg, self.hands, self.home, self.cv, self.mon = bus, cfg, hands, home, cv, mon
        self.multi = len(hands) > 1

    def source(self, hs: ServedHand) -> str:
        """Where this hand's models come from: its own trainer, else the home hand's."""
        return hs.hand_id if hs.own_trainer else self.home

    def load(self, src: str, version: str, only: ServedHand | None = None) -> None:
        """Fetch ``version`` from the trainer under ``src`` and give it to every hand that takes its
        models from there and wants it (or to ``only``). One fetch and fold per model, shared."""
        cfg = self.cfg
        with self.cv:
            takers = [only] if only is not None else [hs for hs in self.hands.values() if self.source(hs) == src]

        def fail(why: str, refused: bool = False) -> None:
            log.warning("model %s (from %s): %s", version, src, why)
            with self.cv:
                for hs in takers:
                    hs.st.error = f"model {version}: {why}"
                    hs.st.refused += int(refused)

        if not takers:
            return
        try:
            rep = self.bus.view(src).query("model/get", ModelQuery(version=version), timeout_s=30.0)
        except BusError as err:
            return fail(f"cannot fetch: {err}")
        if not rep.ok:
            return fail(rep.error)
        try:
            net = FoldedNetwork.load(rep.artifact, cfg, dtype=cfg.stabilizer.dtype)
        except ModelFormatError as err:
            log.error("refused model %s, keeping the one in use: %s", rep.version, err)
            self.mon.text("events", f"optimizer: refused model {rep.version}: {err}", level="ERROR")
            return fail(f"refused: {err}", refused=True)
        took = []
        with self.cv:
            for hs in takers:
                st = hs.st
                if st.want not in (None, "latest", version, rep.version) or self.source(hs) != src:
                    continue  # asked for another model meanwhile, or its source changed
                st.net, st.version, st.error = net, rep.version, ""
                if st.algorithm not in controllers.REGISTRY or controllers.get(st.algorithm).needs_model:
                    # rebuilt over the new model at its next step; a controller that uses none
                    # goes on as it is (rebuilt, it would lose its state mid-trial: a figure that
                    # would depend on when another hand's training ended)
                    st.gen += 1
                took.append(hs.hand_id)
        if took:
            log.info("using model %s for %s", rep.version, ", ".join(took))
            self.mon.text("events", f"optimizer: using model {rep.version}" + (f" for {', '.join(took)}" if self.multi else ""))

    def load_in_background(self, src: str, version: str, only: ServedHand | None = None) -> None:
        # never a nested query on zenoh's callback thread
        threading.Thread(target=self.load, args=(src, version, only), daemon=True).start()

    def on_alive(self, src: str, service: str, up: bool) -> None:
        if service != "trainer" or not up:
            return
        with self.cv:
            hs = self.hands.get(src)
            if hs is not None and src != self.home and not hs.own_trainer:
                hs.own_trainer = True  # this hand has its trainer: its models come from there now
                hs.st.version, hs.st.net = "", None
            need = any(self.source(h) == src and not h.st.version for h in self.hands.values())
        if need:  # a trainer (re)appeared and a hand it serves has no model yet: it may hold one
            self.load_in_background(src, "latest")
