"""Online adaptation in the optimizer: for a controller that adapts (``adapts``), the fine-tune that
is due goes to the trainer with the recent window, and a kept model is swapped in under that
controller (lockstep: at that very step, the hand waiting; real time: beside the loop)."""

from __future__ import annotations

import logging
import threading
from typing import Any, Callable

from grasp_stabilizer.services.optimizer.service.factory import make_objective
from grasp_stabilizer.services.optimizer.service.hands import ServedHand
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.msgs import FinetuneRequest, HandState
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork, ModelFormatError
from grasp_stabilizer.shared.runtime.bus import BusError

log = logging.getLogger("grasp.optimizer")


class FineTuneLoop:
    """Fine-tunes of the hands' running models (shares the node's lock ``cv``); ``source(hand)``
    names the trainer a hand's models come from."""

    def __init__(self, bus: Any, cfg: Config, cv: threading.Condition, mon: Any, source: Callable[[ServedHand], str]):
        self.bus, self.cfg, self.cv, self.mon, self.source = bus, cfg, cv, mon, source

    def adapt(
        self,
        hs: ServedHand,
        ctrl: Any,
        base: str,
        window: tuple[list[list[float]], list[list[float]], list[list[float]]],
        seed: int,
    ) -> None:
        """One fine-tune of the hand's running model on ``window`` (the trainer validates it); swap
        it in under ``ctrl`` if it was kept and ``ctrl`` is still the trial's controller. Lockstep:
        called on the worker, the hand waits for it; real time: on its own thread, the loop goes on."""
        st, cfg = hs.st, self.cfg
        s, i, u = window
        try:
            rep = self.bus.view(self.source(hs)).query(
                "train/finetune", FinetuneRequest(base_version=base, s=s, i=i, u=u, seed=seed), timeout_s=cfg.adapt.timeout_s
            )
            if not rep.ok:
                raise BusError(rep.error)
            net = FoldedNetwork.load(rep.artifact, cfg, dtype=cfg.stabilizer.dtype) if rep.accepted else None
        except (BusError, ModelFormatError) as err:
            log.warning("fine-tune of %s failed: %s", base, err)
            with self.cv:
                st.adapt_refused += 1
                st.adapting = False
            return
        with self.cv:
            st.adapting = False
            if net is None:
                st.adapt_refused += 1
            elif st.ctrl is ctrl and st.version == base:
                ctrl.use_model(net, lambda batch, c: make_objective(net, c, batch))
                st.net, st.version = net, rep.version
                st.adapt_swaps += 1
        verdict = f"swapped in {rep.version}" if net is not None else "refused"
        fmt = lambda x: "nan" if x is None else f"{x:.5f}"  # noqa: E731 - a diverged fine-tune has no error
        log.info("fine-tune of %s: held-out L_origin %s -> %s, %s", base, fmt(rep.base_error), fmt(rep.new_error), verdict)
        self.mon.text(
            "events",
            f"optimizer: fine-tune of {base}: held-out L_origin {fmt(rep.base_error)} -> {fmt(rep.new_error)}, {verdict}",
        )

    def maybe_adapt(self, hs: ServedHand, ctrl: Any, state: HandState) -> None:
        """Start the fine-tune that is due (controllers with ``adapts``), one at a time per hand."""
        st = hs.st
        if not getattr(ctrl, "adapts", False) or not ctrl.due():
            return
        with self.cv:
            if st.adapting or not st.version:
                return
            st.adapting = True
            base = st.version
        args = (hs, ctrl, base, ctrl.window(), ctrl.step_index)
        if state.lockstep:
            self.adapt(*args)  # deterministic: the swap lands at this step, the hand waits
        else:
            threading.Thread(target=self.adapt, args=args, name="finetune", daemon=True).start()
