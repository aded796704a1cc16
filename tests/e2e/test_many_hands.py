"""One optimizer serving four simulated hands, every service its own process, in lockstep: each
hand's commands are exactly those a single-hand system gives it with the same seeds, while the
hands' steps share the optimizer's kernel call (with ``stabilizer.stack_hands=false``, the
bit-identical per-hand path)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from grasp_stabilizer.apps.system import hand_clients, hand_ids, launch
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.model.predictive_model import ModelHeader
from grasp_stabilizer.shared.model.torch_model import save_model
from tests.conftest import random_model

HANDS = hand_ids("mh0", 4)
SERVICES = ("sim_hand", "hand_io", "optimizer", "trainer")
STEPS = 40


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("many-hands")
    cfg = build_config()
    save_model(d / "models" / "mh.safetensors", random_model(cfg, seed=11), ModelHeader.from_config(cfg, version="mh"))
    return d


def _run(data_dir, logs, hands, parallel, seeds_of=None):
    """Hammer trials of hands[k] with sim seed 20 + k, all at once when ``parallel``; each hand's
    figures, and the largest number of hands the optimizer stepped together. ``seeds_of``: on a
    single hand, one trial after another for each of these hands' seeds, figures under their names."""
    # stack_hands off: the hands' products go through one by one, bit-identical to a hand alone (stacked,
    # they agree to float32 rounding per step, tests/unit/test_fused.py, and a trial is chaotic in that)
    base = {"data_dir": str(data_dir), "bus.hand_id": hands[0], "stabilizer.stack_hands": False}
    with launch(base, services=SERVICES, topology="router", log_dir=logs, hands=hands if len(hands) > 1 else ()) as sysp:
        clients = hand_clients(sysp, hands, SERVICES)
        batch = [1]
        subs = [c.bus.subscribe("optimizer/stats", lambda s: batch.append(s.batch_hands)) for c in clients.values()]
        try:
            for c in clients.values():
                c.wait_model("mh")
            out: dict[str, object] = {}
            errors: list[BaseException] = []

            def trial(k: int, h: str) -> None:
                try:
                    out[h] = clients[h].trial(STEPS, "optimizer", seed=20 + k, task="hammer")
                except BaseException as err:  # reported below, with the hand's name
                    errors.append(RuntimeError(f"hand {h}: {err}"))

            if parallel:
                threads = [threading.Thread(target=trial, args=(k, h)) for k, h in enumerate(hands)]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join(timeout=600)
            else:
                for k, h in enumerate(seeds_of or hands):
                    try:
                        out[h] = clients[hands[0]].trial(STEPS, "optimizer", seed=20 + k, task="hammer")
                    except BaseException as err:
                        errors.append(RuntimeError(f"hand {h} alone: {err}"))
            assert not errors, errors
        finally:
            for s in subs:
                s.undeclare()
            for c in clients.values():
                c.close()
    assert not sysp.killed, f"did not stop on SIGINT: {sysp.killed} (logs in {sysp.logs})"
    return out, max(batch)


def test_four_hands_through_one_optimizer_equal_single_hand_runs(data_dir, tmp_path):
    many, most_together = _run(data_dir, tmp_path / "many", HANDS, parallel=True)
    assert most_together > 1, "the hands' steps never shared the optimizer's computation"
    # the reference: a single-hand system, the same trials one after another
    alone, _ = _run(data_dir, tmp_path / "alone", ("solo",), parallel=False, seeds_of=HANDS)
    for h in HANDS:
        a, b = many[h], alone[h]
        assert a.command_steps_ok and b.command_steps_ok
        assert all(c is not None for c in a.commands[1:-1])
        assert a.commands[1:-1] == b.commands[1:-1], f"hand {h}: commands differ from its single-hand run"
        assert np.array_equal(a.l_eval, b.l_eval), f"hand {h}: L_eval differs"
    # four seeds, four different trials: the comparison is not of one trajectory with itself
    assert len({tuple(np.round(many[h].l_eval, 9)) for h in HANDS}) == len(HANDS)
