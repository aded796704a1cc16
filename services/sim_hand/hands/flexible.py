"""The project's hand: a flexible, under-actuated, tendon-driven five-finger hand after the paper's
Musashi hand (``assets/hand.xml``): 4 muscles as position servos on tendon length, 9 load cells."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from grasp_stabilizer.services.sim_hand.hands import HandBinding, SimHandModel, register

HAND_XML = Path(__file__).parents[1] / "assets" / "hand.xml"
MUSCLES = ("m1", "m2", "m3", "m4")
LOADCELLS = ("C_index", "C_middle", "C_ring", "C_little", "C_thumb", "C_palm0", "C_palm1", "C_palm2", "C_palm3")


#: the load cells' places at a power grasp, hand frame, mm from the grip point (the mean over the
#: hammer, vacuum and broom grasps; the fingertips move ~9 mm between them): the holding layout
LOADCELL_POS_MM = (
    (24.9, 33.7, 12.4),
    (24.9, 11.3, 12.4),
    (24.9, -11.2, 12.4),
    (24.9, -33.7, 12.4),
    (24.0, -26.3, -14.6),
    (-16.5, 33.7, 0.0),
    (-16.5, 11.2, 0.0),
    (-16.5, -11.2, 0.0),
    (-16.5, -33.7, 0.0),
)


class FlexibleHand(SimHandModel):
    """The project's hand (the default): ``assets/hand.xml`` as it is."""

    name = "flexible"
    order = 0
    description = "the project's hand after the paper's: 4 muscles (position servos on tendon length), 9 load cells"
    #: in front of the palm pads
    grip_point_hand = np.array([0.0295, 0.0, 0.060])
    preset = {"hand.n_muscles": len(MUSCLES), "hand.n_loadcells": len(LOADCELLS)}  # the config's defaults

    def loadcell_pos_mm(self, settings: Any = None) -> list[list[float]]:
        return [list(p) for p in LOADCELL_POS_MM]

    def spec(self, settings: Any = None) -> Any:
        import mujoco

        return mujoco.MjSpec.from_file(str(HAND_XML))

    def bind(self, model: Any, settings: Any = None) -> HandBinding:
        import mujoco

        m = model
        adr = lambda n: m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, n)]  # noqa: E731
        l_adr = np.array([adr(f"l_{k}") for k in MUSCLES])
        v_adr = np.array([adr(f"ldot_{k}") for k in MUSCLES])
        f_adr = np.array([adr(f"F_{k}") for k in MUSCLES])
        c_adr = np.array([adr(c) for c in LOADCELLS])
        assert np.all(np.diff(c_adr) == 1), "hand.xml must declare the nine touch sensors consecutively"

        def apply(d: Any, target_m: np.ndarray) -> None:
            d.ctrl[:] = target_m

        return HandBinding(
            channels=MUSCLES,
            loadcells=LOADCELLS,
            ctrl_min_m=m.actuator_ctrlrange[:, 0].copy(),
            ctrl_max_m=m.actuator_ctrlrange[:, 1].copy(),
            max_tension_n=-m.actuator_forcerange[:, 0].copy(),
            loadcell_slice=slice(int(c_adr[0]), int(c_adr[-1]) + 1),
            length_m=lambda d: d.sensordata[l_adr],
            velocity_m_s=lambda d: d.sensordata[v_adr],
            tension_n=lambda d: -d.sensordata[f_adr],
            apply=apply,
        )

    def digest(self) -> bytes:
        return super().digest() + HAND_XML.read_bytes()


register(FlexibleHand())
