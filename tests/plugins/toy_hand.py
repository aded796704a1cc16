"""A hand plug-in, exactly as docs/hands.md writes one: a user's own MuJoCo model (here a
two-finger gripper, in MJCF) brought in as a simulated hand. Named in the config's ``plugins``;
chosen with ``--hand pincer``."""

from __future__ import annotations

from typing import Any

import numpy as np

from grasp_stabilizer.services.sim_hand.hands import HandBinding, SimHandModel, register

# Step 1: the model, in the hand frame every hand shares: the palm faces +x, the fingers point +z
# when open, the hand's width is y. A mocap body "arm", a free body "hand" welded to it, a floor.
MJCF = """
<mujoco model="pincer">
  <option timestep="0.0025" cone="elliptic" impratio="100" integrator="implicitfast"/>
  <default>
    <geom condim="4" friction="0.3 0.01 0.001" solref="0.005 1" contype="1" conaffinity="0" density="1000"/>
    <joint type="hinge" axis="0 1 0" range="0 95" stiffness="0.04" springref="-25" damping="0.01" armature="0.0002"/>
    <site size="0.002" group="3"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="3 3 0.1" conaffinity="1"/>
    <body name="arm" mocap="true" pos="0 0 0.8"/>
    <body name="hand" pos="0 0 0.8">
      <freejoint/>
      <geom name="palm" type="box" pos="0 0 0.05" size="0.011 0.03 0.05" mass="0.25"/>
      <site name="palm_cell" type="box" pos="0.013 0 0.06" size="0.0035 0.03 0.036" group="4"/>
      <geom name="palm_pad" type="box" pos="0.013 0 0.06" size="0.002 0.028 0.035" mass="0.005"/>
      <site name="anchor_a" pos="0 0.015 0.02"/> <site name="a_s0" pos="0.013 0.015 0.094"/>
      <site name="anchor_b" pos="0 -0.015 0.02"/> <site name="b_s0" pos="0.013 -0.015 0.094"/>
      <body name="a1" pos="0.004 0.015 0.1">
        <joint name="a_mcp"/>
        <geom type="capsule" size="0.0085" fromto="0 0 0 0 0 0.035" mass="0.012"/>
        <site name="a_s1" pos="0.0085 0 0.012"/> <site name="a_s1b" pos="0.0085 0 0.03"/>
        <body name="a2" pos="0 0 0.035">
          <joint name="a_pip"/>
          <geom name="a_pad" type="capsule" size="0.0085" fromto="0 0 0 0 0 0.04" mass="0.01"/>
          <site name="a_s2" pos="0.0085 0 0.008"/> <site name="a_s2b" pos="0.0085 0 0.03"/>
          <site name="a_cell" type="box" pos="0 0 0.02" size="0.0105 0.0105 0.03" group="4"/>
        </body>
      </body>
      <body name="b1" pos="0.004 -0.015 0.1">
        <joint name="b_mcp"/>
        <geom type="capsule" size="0.0085" fromto="0 0 0 0 0 0.035" mass="0.012"/>
        <site name="b_s1" pos="0.0085 0 0.012"/> <site name="b_s1b" pos="0.0085 0 0.03"/>
        <body name="b2" pos="0 0 0.035">
          <joint name="b_pip"/>
          <geom name="b_pad" type="capsule" size="0.0085" fromto="0 0 0 0 0 0.04" mass="0.01"/>
          <site name="b_s2" pos="0.0085 0 0.008"/> <site name="b_s2b" pos="0.0085 0 0.03"/>
          <site name="b_cell" type="box" pos="0 0 0.02" size="0.0105 0.0105 0.03" group="4"/>
        </body>
      </body>
    </body>
  </worldbody>
  <equality><weld body1="arm" body2="hand" solref="0.02 1"/></equality>
  <!-- Step 2: the channels. Here a tendon per finger with a position servo on its length: the
       actuator's ctrlrange is the target range the driver declares -->
  <tendon>
    <spatial name="ta"><site site="anchor_a"/><site site="a_s0"/><site site="a_s1"/><site site="a_s1b"/><site site="a_s2"/><site site="a_s2b"/></spatial>
    <spatial name="tb"><site site="anchor_b"/><site site="b_s0"/><site site="b_s1"/><site site="b_s1b"/><site site="b_s2"/><site site="b_s2b"/></spatial>
  </tendon>
  <actuator>
    <position name="ta" tendon="ta" kp="4000" forcerange="-120 0" ctrlrange="0.05 0.20"/>
    <position name="tb" tendon="tb" kp="4000" forcerange="-120 0" ctrlrange="0.05 0.20"/>
  </actuator>
  <!-- Step 3: the load cells, touch sensors declared consecutively -->
  <sensor>
    <touch name="C_a" site="a_cell"/> <touch name="C_b" site="b_cell"/> <touch name="C_palm" site="palm_cell"/>
  </sensor>
</mujoco>
"""


class Pincer(SimHandModel):
    """A two-finger gripper as a simulated hand."""

    name = "pincer"
    description = "a two-finger gripper (docs/hands.md's recipe): 2 tendons, 3 load cells"
    grip_point_hand = np.array([0.0295, 0.0, 0.085])  # Step 4: where a handle sits in the grasp
    # Step 5: the sizes (and any limit that differs from the project's hand, with its reason)
    preset = {"hand.n_muscles": 2, "hand.n_loadcells": 3}

    def spec(self, settings: Any = None) -> Any:
        import mujoco

        return mujoco.MjSpec.from_string(MJCF)

    def bind(self, model: Any, settings: Any = None) -> HandBinding:
        import mujoco

        m = model
        tendons = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, t) for t in ("ta", "tb")])
        first = m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "C_a")]

        def apply(d: Any, target_m: np.ndarray) -> None:
            d.ctrl[:] = target_m  # a position actuator is its own servo: once a control period

        return HandBinding(
            channels=("finger_a", "finger_b"),
            loadcells=("tip_a", "tip_b", "palm"),
            ctrl_min_m=m.actuator_ctrlrange[:, 0].copy(),
            ctrl_max_m=m.actuator_ctrlrange[:, 1].copy(),
            max_tension_n=-m.actuator_forcerange[:, 0].copy(),
            loadcell_slice=slice(int(first), int(first) + 3),
            length_m=lambda d: d.ten_length[tendons],
            velocity_m_s=lambda d: d.ten_velocity[tendons],
            tension_n=lambda d: -d.actuator_force.copy(),
            apply=apply,
        )


register(Pincer())
