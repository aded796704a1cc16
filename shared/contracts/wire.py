"""The driver link's wire conversion: :class:`grasp_stabilizer.shared.contracts.sensing.RawSensors` <-> ``RawSensorsMsg``.

One place for both directions, used by the bridge kit (the sending side) and hand-IO (the
receiving side). Light: numpy and the message types only.
"""

from __future__ import annotations

import numpy as np

from grasp_stabilizer.shared.contracts.msgs import RawSensorsMsg
from grasp_stabilizer.shared.contracts.sensing import RawSensors


def to_raw(msg: RawSensorsMsg) -> RawSensors:
    """A received reading as arrays (SI units kept)."""
    return RawSensors(
        muscle_length_m=np.array(msg.muscle_length_m),
        muscle_velocity_m_s=np.array(msg.muscle_velocity_m_s),
        muscle_tension_n=np.array(msg.muscle_tension_n),
        loadcell_n=np.array(msg.loadcell_n),
        hand_time_s=msg.hand_time_s,
    )


def to_msg(raw: RawSensors, step: int, episode: int) -> RawSensorsMsg:
    """A reading to send, with its step counter and grasp episode."""
    return RawSensorsMsg(
        step=step,
        episode=episode,
        hand_time_s=float(raw.hand_time_s),
        muscle_length_m=np.asarray(raw.muscle_length_m, float).tolist(),
        muscle_velocity_m_s=np.asarray(raw.muscle_velocity_m_s, float).tolist(),
        muscle_tension_n=np.asarray(raw.muscle_tension_n, float).tolist(),
        loadcell_n=np.asarray(raw.loadcell_n, float).tolist(),
    )
