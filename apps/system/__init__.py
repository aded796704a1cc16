"""Driving a running system: start the services as processes (:mod:`.launch`), and a client that
collects, trains and runs trials over the bus (:mod:`.client`; a trial's recording and figures:
:mod:`.trial`); the demo (:mod:`.demo`). Used by the CLI (``up``, ``collect``, ``train``,
``stabilize``, ``demo``), the experiment and the end-to-end tests."""

from grasp_stabilizer.apps.system.client import HISTORY_WAIT_S, SystemClient, client_config, hand_clients
from grasp_stabilizer.apps.system.demo import run_demo
from grasp_stabilizer.apps.system.launch import PER_HAND, Launch, _processes, free_port, hand_ids, launch, listen_port
from grasp_stabilizer.apps.system.trial import HandTrialFigures, TrialFailed, TrialFigures, summed_tension_n

__all__ = [
    "HISTORY_WAIT_S",
    "PER_HAND",
    "HandTrialFigures",
    "Launch",
    "SystemClient",
    "TrialFailed",
    "TrialFigures",
    "_processes",
    "client_config",
    "free_port",
    "hand_clients",
    "hand_ids",
    "launch",
    "listen_port",
    "run_demo",
    "summed_tension_n",
]
