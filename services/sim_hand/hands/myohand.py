"""MyoSuite's MyoHand (``myo-sim``): 39 Hill-type muscles and 23 joints, derived from the MoBL and
2nd-Hand OpenSim models, brought in as a user would bring their own MuJoCo hand (docs/hands.md).

What this file does to it, and why:

* **Channels**: groups of muscles (:class:`Settings.channels`) are the controllable inputs u, each
  muscle with a weight (1 each by default): a grip direction rather than one tendon. A channel's
  state is the weighted mean muscle-tendon length and velocity of its muscles and their summed
  force; its servo asks each muscle for its weight's share of the pull. The other muscles hold a tone (:class:`Settings.tone`).
* **A length servo per channel**, as a musculoskeletal robot's low-level muscle controller: every
  physics step, the channel asks ``k (l - l_target)`` newtons (pull only, capped at what its
  muscles can give) of its muscles as excitation ``F / sum(F_max)``; what they pull then follows
  their activation and force-length-velocity curves. ``k`` is the project's hand's servo
  stiffness (4000 N/m), so that a millimetre of u asks about the same newtons on both hands.
* **The wrist is locked** (``pro_sup_r``, ``deviation_r``, ``flexion_r`` deleted): the finger flexors
  cross the wrist and would flex it away from the tool, and the scripted arm stands for the
  robot's wrist. The muscles that then span no joint (wrist and forearm) are deleted: they could
  do nothing and cost compute.
* **Load cells**: a touch sensor on a site enclosing each collision capsule that meets the handle
  in a power grasp (:class:`Settings.loadcells`), added through the MjSpec; MyoHand has none.
* **Contacts**: no contact parameter of MyoHand is changed. The tool's geoms take contact priority
  (``priority=1``), so the tool's friction, softness and torsional friction decide every contact
  with the hand, as the project's hand's low pads let them: MyoHand's own capsules (friction 1,
  condim 3) would otherwise decide for every tool. The arm's capsules (humerus, ulna, radius)
  collide with nothing: the scripted arm is the robot's, not part of the hand (the project's hand
  has no forearm either).
* **Solver**: MyoHand's 2 ms step; elliptic cones, impratio 1000 and 10 noslip iterations hold a
  tool at rest (measured, hammer at rest: 0.11 deg of turn at 10 s, 0.20 at 30 s; impratio 100
  with the same noslip: 0.20 and 0.97, still turning); dense Jacobians (32 dofs: faster).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from grasp_stabilizer.services.sim_hand.hands import HandBinding, SimHandModel, register

#: the pinned model (pyproject's ``sim`` extra): its build API changes between versions
MYO_SIM_VERSION = "0.2.3"

_WRIST_JOINTS = ("pro_sup_r", "deviation_r", "flexion_r")
_WRIST_MUSCLES = ("ECRL_r", "ECRB_r", "ECU_r", "FCR_r", "FCU_r", "PL_r", "PT_r", "PQ_r")
_ARM_GEOMS = ("humerus_coll_r", "ulna_coll_r", "radius_coll_r", "radius_coll_2_r", "radius_coll_3_r")
#: MyoHand's bones as built (fingers along +x, palm facing -z): a point on the palm between the
#: middle finger's metacarpal head and its proximal phalanx, and the tilt of the line across the
#: metacarpal heads (the little finger's sits 13 mm below the index's over 34 mm)
_PALM_POINT = np.array([0.60, 0.008, 0.17])
_PALM_TILT_RAD = 0.36


class Settings(BaseModel):
    """MyoHand's settings (``hands.myohand.*``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    channels: dict[str, list[str] | dict[str, float]] = Field(
        default_factory=lambda: {
            "index_middle_flexion": ["FDS2_r", "FDS3_r", "FDP2_r", "FDP3_r"],
            "ring_little_flexion": ["FDS4_r", "FDS5_r", "FDP4_r", "FDP5_r"],
            "thumb_flexion": ["FPL_r"],
            "thumb_opposition": ["OP_r"],
        },
        min_length=1,
        description="The controllable inputs u: each a group of MyoHand muscles (the paper's four by default), a list "
        "(each muscle alike) or muscle -> weight (> 0): its share of the channel's pull and of its length.",
    )
    tone: dict[str, float] = Field(
        default_factory=lambda: dict.fromkeys(
            ("EDC2_r", "EDC3_r", "EDC4_r", "EDC5_r", "EDM_r", "EIP_r", "EPL_r", "EPB_r", "APL_r"), 0.02
        ),
        description="Excitation (0..1) held by muscles outside the channels (the others hold none): the extensors' "
        "tone opens the hand when the flexors let go.",
    )
    servo_stiffness_n_per_m: float = Field(
        4000.0, gt=0, description="The channel servo's tension per metre of length above its target, N/m."
    )
    servo_range_below_m: float = Field(
        0.04,
        gt=0,
        description="How far below its muscles' shortest length a channel's target may go, m (the servo then pulls "
        "that far times its stiffness).",
    )
    servo_range_above_m: float = Field(
        0.03,
        gt=0,
        description="How far above its muscles' longest length a channel's target may go, m (a target above the "
        "channel's length pulls nothing: room for the paper's u_max of +20 mm over any grasp posture).",
    )
    loadcells: list[str] = Field(
        default_factory=lambda: [
            *(f"{seg}{k}_coll_r" for k in (2, 3, 4) for seg in ("proxph", "midph", "distph")),
            "5proxph_coll_r",
            "5midph_coll_r",
            "5distph_coll_r",
            "proximal_thumb_coll_r",
            "distal_thumb_coll_r",
            "1mcskin_r",
            "2mcskin_coll_r",
            "3mcskin_coll_r",
            "4mcski_r",
            "5mcskin_r",
        ],
        min_length=1,
        description="MyoHand collision geoms that carry a load cell (a touch sensor on a site enclosing the geom).",
    )
    loadcell_margin_m: float = Field(0.002, ge=0, description="How far a load cell's site reaches beyond its geom, m.")

    @field_validator("tone")
    @classmethod
    def _tone_is_an_excitation(cls, v: dict[str, float]) -> dict[str, float]:
        bad = {k: x for k, x in v.items() if not 0.0 <= x <= 1.0}
        if bad:
            raise ValueError(f"an excitation lies in [0, 1]: {bad}")
        return v

    open_thumb_rad: tuple[float, float] = Field(
        (-0.5, 0.7),
        description="The thumb's pre-grasp posture (cmc_abduction_r, cmc_flexion_r), rad: out of the handle's way.",
    )


#: where each default load cell's geom sits at a power grasp, hand frame, mm from the grip point
#: (the mean over the hammer, vacuum and broom grasps; a finger's cells move up to ~20 mm between
#: them): the holding layout (shared/contracts/holding.py). A cell outside it leaves the hand without one.
LOADCELL_POS_MM: dict[str, tuple[float, float, float]] = {
    "proxph2_coll_r": (-15.4, 23.7, 20.7),
    "midph2_coll_r": (12.6, 22.0, 16.0),
    "distph2_coll_r": (20.4, 18.1, -0.7),
    "proxph3_coll_r": (-20.7, 4.3, 23.9),
    "midph3_coll_r": (8.9, 0.7, 18.7),
    "distph3_coll_r": (18.4, -2.9, -1.0),
    "proxph4_coll_r": (-20.7, -11.5, 20.7),
    "midph4_coll_r": (6.6, -14.6, 18.2),
    "distph4_coll_r": (16.9, -15.7, 1.4),
    "5proxph_coll_r": (-17.7, -25.1, 14.9),
    "5midph_coll_r": (5.3, -27.3, 16.2),
    "5distph_coll_r": (17.0, -26.9, 3.2),
    "proximal_thumb_coll_r": (-21.5, 55.1, -2.2),
    "distal_thumb_coll_r": (-14.5, 59.3, 16.7),
    "1mcskin_r": (-18.5, 31.6, -28.9),
    "2mcskin_coll_r": (-34.4, 17.8, -11.6),
    "3mcskin_coll_r": (-40.3, 4.6, -10.0),
    "4mcski_r": (-39.5, -7.5, -10.8),
    "5mcskin_r": (-33.7, -19.2, -16.8),
}


def _rotation() -> np.ndarray:
    """Rows: the hand frame's axes in MyoHand's built frame (x palm normal, y across the palm, z the fingers)."""
    y = np.array([0.0, np.cos(_PALM_TILT_RAD), np.sin(_PALM_TILT_RAD)])
    z = np.array([1.0, 0.0, 0.0])
    return np.stack([np.cross(y, z), y, z])


class MyoHand(SimHandModel):
    """MyoSuite's MyoHand as a simulated hand (see the module doc); its settings: :class:`Settings`."""

    name = "myohand"
    order = 10
    description = "MyoSuite's MyoHand (myo-sim): 39 Hill-type muscles, 23 joints; 4 channels of muscles, 19 load cells"
    #: the handle's axis 31 mm in front of the palm point, 15 mm towards the wrist: the cavity of
    #: a power grasp around a 28 mm handle (found by a clearance map of the curled fingers)
    grip_point_hand = np.array([0.031, 0.0, -0.015])
    tool_contact = {"priority": 1}
    grasp_rate_m_s = 0.02  # slower than the project's hand: MyoHand's light fingers would overshoot
    grasp_hold_s = 0.1  # the tension must hold this long: a free finger's transient is not a grasp
    needs = ("myo_sim",)
    # the sizes come from the settings (sizes()). The u range, rate limit and unit scales stay the
    # project's hand's: the servo has the project's hand's stiffness, so u = -5 mm asks ~20 N more
    # of a channel on either hand; MyoHand's summed channel tensions during a grasp (40-120 N) and
    # its load cells (0-20 N) sit in the paper's units (N/200, N/10) as the project's hand's do.
    preset: dict[str, Any] = {}

    def sizes(self, settings: Settings | None = None) -> tuple[int, int]:
        st = settings or Settings()
        return len(st.channels), len(st.loadcells)

    def settings(self, hands_cfg: dict[str, Any] | None = None) -> Settings:
        return Settings(**(hands_cfg or {}).get(self.name, {}))

    def loadcell_pos_mm(self, settings: Settings | None = None) -> list[list[float]] | None:
        cells = (settings or Settings()).loadcells
        if not all(c in LOADCELL_POS_MM for c in cells):
            return None
        return [list(LOADCELL_POS_MM[c]) for c in cells]

    def placement_weld(self, eq: Any) -> None:
        set_weld_at_origin(eq)

    def spec(self, settings: Settings | None = None) -> Any:
        import mujoco
        from myo_sim.build import compose

        st = settings or Settings()
        hand = compose.build_right_hand_from_arm_spec()
        for j in _WRIST_JOINTS:
            hand.delete(hand.joint(j))
        in_use = {m for ms in st.channels.values() for m in ms} | set(st.tone)
        for name in _WRIST_MUSCLES:
            if name not in in_use:
                hand.delete(hand.actuator(name))
                hand.delete(hand.tendon(name.replace("_r", "_tendon_r")))
        for g in _ARM_GEOMS:
            hand.geom(g).contype = 0
            hand.geom(g).conaffinity = 0
        _delete_unused_sites(hand)
        self._add_loadcells(hand, st)

        world = mujoco.MjSpec()
        o = world.option
        o.timestep = 0.002
        o.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        o.impratio = 1000
        o.noslip_iterations = 10
        o.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        o.jacobian = mujoco.mjtJacobian.mjJAC_DENSE  # 32 dofs: dense is ~20 % faster a step than sparse (measured)
        world.worldbody.add_light(pos=[0, -1, 2], dir=[0, 0.5, -1])
        world.worldbody.add_geom(
            name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1], rgba=[0.5, 0.55, 0.6, 1], condim=3, conaffinity=1
        )
        world.worldbody.add_body(name="arm", mocap=True, pos=[0, 0, 0.8])
        body = world.worldbody.add_body(name="hand", pos=[0, 0, 0.8])
        body.add_freejoint(name="wrist")
        R = _rotation()
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, R.flatten())
        frame = body.add_frame(pos=(-R @ _PALM_POINT).tolist(), quat=quat.tolist())
        world.attach(hand, prefix="myo/", frame=frame)
        weld = world.add_equality(
            name="wrist_weld", type=mujoco.mjtEq.mjEQ_WELD, name1="arm", name2="hand", objtype=mujoco.mjtObj.mjOBJ_BODY
        )
        weld.solref = [0.02, 1.0]
        set_weld_at_origin(weld)
        return world

    def _add_loadcells(self, hand: Any, st: Settings) -> None:
        """A touch sensor per named collision geom, on a capsule site enclosing it (same body, same
        frame, ``loadcell_margin_m`` larger). The geom frames are read off a compile of the hand."""
        import mujoco

        m = hand.compile()
        for name in st.loadcells:
            g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
            if g < 0:
                raise ValueError(f"hands.myohand.loadcells: MyoHand has no geom {name!r}")
            body = hand.body(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g])))
            size = m.geom_size[g].copy()
            # capsules and cylinders: radius and half-length; boxes and ellipsoids: all three
            three = m.geom_type[g] in (mujoco.mjtGeom.mjGEOM_ELLIPSOID, mujoco.mjtGeom.mjGEOM_BOX)
            size[: 3 if three else 2] += st.loadcell_margin_m
            site = body.add_site(
                name=f"lc_{name}",
                type=mujoco.mjtGeom(int(m.geom_type[g])),
                size=size.tolist(),
                pos=m.geom_pos[g].tolist(),
                quat=m.geom_quat[g].tolist(),
                group=4,
                rgba=[0.2, 0.8, 0.2, 0.15],
            )
            hand.add_sensor(
                name=f"C_{name}", type=mujoco.mjtSensor.mjSENS_TOUCH, objtype=mujoco.mjtObj.mjOBJ_SITE, objname=site.name
            )

    def before_grasp(self, model: Any, data: Any, settings: Settings | None = None) -> None:
        import mujoco

        st = settings or Settings()
        for joint, q in zip(("cmc_abduction_r", "cmc_flexion_r"), st.open_thumb_rad):
            data.qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"myo/{joint}")]] = q
        mujoco.mj_forward(model, data)

    def bind(self, model: Any, settings: Settings | None = None) -> HandBinding:
        import mujoco

        st = settings or Settings()
        m = model
        act = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"myo/{n}")  # noqa: E731
        names = tuple(st.channels)
        n = len(names)
        avg = np.zeros((n, m.nu))  # channel mean over its muscles (weighted)
        member = np.zeros((n, m.nu))  # 1 where a muscle belongs to a channel
        weight = np.zeros((n, m.nu))  # its share of the channel's pull (1 each in a list)
        for k, ms in enumerate(st.channels.values()):
            if not ms:
                raise ValueError(f"hands.myohand.channels.{names[k]}: a channel needs at least one muscle")
            ws = ms if isinstance(ms, dict) else dict.fromkeys(ms, 1.0)
            for mus, w in ws.items():
                a = act(mus)
                if a < 0:
                    raise ValueError(f"hands.myohand.channels.{names[k]}: MyoHand has no muscle {mus!r}")
                if member[:, a].any():
                    raise ValueError(f"hands.myohand.channels.{names[k]}: muscle {mus!r} is in two channels")
                if not w > 0:
                    raise ValueError(f"hands.myohand.channels.{names[k]}: muscle {mus!r} has weight {w}; a weight is > 0")
                member[k, a], weight[k, a] = 1.0, float(w)
            avg[k] = weight[k] / weight[k].sum()
        in_channel = member.sum(axis=0) > 0
        tone = np.zeros(m.nu)
        for mus, level in st.tone.items():
            a = act(mus)
            if a < 0:
                raise ValueError(f"hands.myohand.tone: MyoHand has no muscle {mus!r}")
            tone[a] = level
        # a channel asks each muscle for excitation w * pull / sum(w F_max): it pulls the most when its
        # heaviest-weighted muscle is fully excited (each muscle alike: the summed peak isometric force)
        drive = weight @ m.actuator_gainprm[:, 2]
        f_max = drive / weight.max(axis=1)
        lo = avg @ m.actuator_lengthrange[:, 0]
        hi = avg @ m.actuator_lengthrange[:, 1]
        k_servo = st.servo_stiffness_n_per_m
        c_adr = np.array([m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, f"myo/C_{g}")] for g in st.loadcells])
        assert np.all(np.diff(c_adr) == 1), "the load cells' touch sensors must be consecutive"

        def lengths(d: Any) -> np.ndarray:
            return avg @ d.actuator_length

        idx = np.flatnonzero(in_channel)  # the channels' muscles ...
        of = np.argmax(member[:, idx], axis=0)  # ... and the channel of each
        w_idx = weight[of, idx]
        ctrl = tone.copy()  # the others keep their tone
        pull = np.zeros(n)

        def apply(d: Any, target_m: np.ndarray) -> None:
            # per physics step: kept to a few numpy calls, in place
            np.dot(avg, d.actuator_length, out=pull)
            np.subtract(pull, target_m, out=pull)
            np.multiply(pull, k_servo, out=pull)
            np.clip(pull, 0.0, f_max, out=pull)
            np.divide(pull, drive, out=pull)
            ctrl[idx] = w_idx * pull[of]
            d.ctrl[:] = ctrl

        return HandBinding(
            channels=names,
            loadcells=tuple(st.loadcells),
            ctrl_min_m=np.maximum(lo - st.servo_range_below_m, 0.25 * lo),  # a length stays > 0
            ctrl_max_m=hi + st.servo_range_above_m,
            max_tension_n=f_max,
            loadcell_slice=slice(int(c_adr[0]), int(c_adr[-1]) + 1),
            length_m=lengths,
            velocity_m_s=lambda d: avg @ d.actuator_velocity,
            tension_n=lambda d: -(member @ d.actuator_force),
            apply=apply,
            servo_each_step=True,
        )

    def digest(self) -> bytes:
        from importlib.metadata import version

        return super().digest() + version("myo-sim").encode()


def _delete_unused_sites(hand: Any) -> None:
    """Delete the sites no tendon passes through and nothing names: the pruned arm's leftovers
    (about half of MyoHand's 491), which only cost kinematics. The fingertip sites stay."""
    import mujoco

    m = hand.compile()
    used = set()
    for t in range(m.ntendon):
        for w in range(m.tendon_adr[t], m.tendon_adr[t] + m.tendon_num[t]):
            kind = int(m.wrap_type[w])
            if kind == int(mujoco.mjtWrap.mjWRAP_SITE):
                used.add(int(m.wrap_objid[w]))
            elif kind in (int(mujoco.mjtWrap.mjWRAP_SPHERE), int(mujoco.mjtWrap.mjWRAP_CYLINDER)) and m.wrap_prm[w] >= 0:
                used.add(int(m.wrap_prm[w]))  # a wrap geom's side site
    for i in range(m.nsite):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, i)
        if i not in used and not name.endswith("tip_r"):
            hand.delete(hand.site(name))


def set_weld_at_origin(eq: Any) -> None:
    """A weld's anchor at body2's origin and its relative pose from the model's reference pose.
    (An ``MjSpec`` weld's default data puts the anchor 1 m off body2's origin: under a heavy body
    the weld then sags and swings, measured 20 cm with MyoHand's 4.6 kg arm and hand.)"""
    data = np.zeros(len(eq.data))
    data[10] = 1.0  # torquescale
    eq.data = data.tolist()


register(MyoHand())
