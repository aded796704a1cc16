"""Tools and tasks for the MuJoCo hand: scene building through MjSpec, no simulation state.

The hand (``assets/hand.xml``) is loaded into an ``MjSpec``; a tool (a handle along the tool's y
axis plus a head), the task's fixtures (a plate, the floor's friction, a second hand) and a weld
that holds the tool in place during the grasp are added here. Every physical parameter of a tool
can be overridden (:class:`ToolParams`); values outside physical sense are refused with the field
named.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from grasp_stabilizer.services.sim_hand import hands, tasks
from grasp_stabilizer.services.sim_hand.hands.flexible import HAND_XML  # noqa: F401 - the project's hand, re-exported
from grasp_stabilizer.services.sim_hand.tasks._geometry import rotate as _rotate

TaskName = str  # a registered task's name (grasp_stabilizer.services.sim_hand.tasks)
HandName = str  # a registered hand's name (grasp_stabilizer.services.sim_hand.hands)


def physics_digest(hand: str | None = None) -> str:
    """A digest of what the simulated physics is: the hand (its model and settings' code, its
    source model's version), the scene, task and simulation code and the MuJoCo version. Data
    collected on the simulated hand is only valid for the physics that made it; caches of such data
    key on this (a contact setting changed in ``hand.xml`` must not reuse datasets recorded
    before). ``hand``: a registered hand's name (default: the default hand)."""
    from importlib.metadata import PackageNotFoundError, version

    here = Path(__file__).parent
    files = [here / "scene.py", here / "sim.py", here / "hands" / "__init__.py", *sorted((here / "tasks").glob("*.py"))]
    h = hashlib.sha256()
    chosen = hands.get(hand or hands.default())
    h.update(chosen.name.encode())
    h.update(chosen.digest())
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    try:
        h.update(version("mujoco").encode())
    except PackageNotFoundError:  # a source tree without the package metadata: the files decide
        pass
    return h.hexdigest()[:16]


class ToolError(ValueError):
    """A tool parameter is outside physical sense; the message names the field."""


class ToolParams(BaseModel):
    """A tool's physical parameters (SI) and its task motion; every field can be overridden."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mass_kg: float = Field(..., gt=0, le=20, description="Total mass of the tool, kg.")
    handle_radius_m: float = Field(..., gt=0.005, le=0.03, description="Radius of the handle, m.")
    handle_length_m: float = Field(..., gt=0.1, le=2.0, description="Length of the handle, m.")
    friction: float = Field(..., gt=0, le=3, description="Friction of the task's contact (plate, floor), Coulomb mu.")
    speed: float = Field(1.0, gt=0, le=5, description="Speed of the task motion, x the default rate.")
    amplitude_m: float = Field(..., gt=0, le=0.5, description="Amplitude of the arm motion, m.")
    head_fraction: float = Field(..., ge=0, lt=1, description="Share of the mass in the tool's head.")
    period_s: float = Field(..., gt=0.1, le=20, description="Period of the task motion at speed 1, s.")
    grip_friction: float = Field(0.7, gt=0, le=3, description="Friction of the handle's surface against the hand's pads.")
    grasp_tension_n: float = Field(
        45.0, gt=0, le=120, description="Muscle tension that defines the feedforward grasp l_target_0, N."
    )
    # the motion's schedule and irregularity: work in bouts, and each cycle's seeded jitter
    bout_work_s: float = Field(0.0, ge=0, le=600, description="Work in bouts: seconds of motion per bout (0: continuous work).")
    bout_rest_s: float = Field(0.0, ge=0, le=600, description="Work in bouts: seconds at rest between bouts.")
    tempo_jitter: float = Field(0.05, ge=0, lt=0.5, description="Relative jitter of each motion cycle's period (uniform +-).")
    amplitude_jitter: float = Field(
        0.15, ge=0, lt=1, description="Relative jitter of each motion cycle's amplitude (uniform +-)."
    )
    # the arm: slowed uniformly, or listening to the grip forecast (services/sim_hand/arm.py)
    arm_scale: float = Field(
        1.0, gt=0, le=1, description="Every stroke's amplitude x this: a uniformly slowed arm (1: the task as planned)."
    )
    arm_listens: bool = Field(
        False,
        description="The arm listens to the grip forecast (grip/forecast): each next stroke's amplitude scaled down "
        "when it says the grip will not hold, back up when it says it will (sim_hand.listening).",
    )
    # the plan as a real arm's controller gives it (services/sim_hand/plan_errors.py; all off by default):
    # what the arm announces on arm/plan against what it does - the motion itself is unchanged
    plan_late_ms: float = Field(
        0.0, ge=0, le=2000, description="The arm's plan reaches the hand late, by up to this (uniform per plan), ms."
    )
    plan_amp_error: float = Field(
        0.0, ge=0, lt=1, description="The executed strokes' amplitude off the announced one, +- this fraction (per stroke)."
    )
    plan_time_error_ms: float = Field(
        0.0, ge=0, le=1000, description="The executed strokes' timing off the announced one, +- this, ms (per stroke)."
    )
    plan_unannounced: bool = Field(
        False, description="A bout starts and stops unannounced: the plan goes on as the arm moves now, working or at rest."
    )
    plan_none: bool = Field(False, description="No plan is published at all (a controller that takes one goes without).")
    task_params: dict[str, float] = Field(
        default_factory=dict,
        description="The task's own tool parameters, with their defaults (its task file declares them: Task.own_tool).",
    )

    @model_validator(mode="after")
    def _bouts_whole(self) -> "ToolParams":
        if (self.bout_work_s > 0) != (self.bout_rest_s > 0):
            raise ValueError("bouts need both a work and a rest time (--bouts WORK,REST), or neither")
        return self

    @property
    def in_bouts(self) -> bool:
        return self.bout_work_s > 0 and self.bout_rest_s > 0

    def resolved(self) -> dict[str, float]:
        """The keys reported by ``sim run`` and experiments."""
        return {
            "mass_kg": self.mass_kg,
            "handle_radius_m": self.handle_radius_m,
            "handle_length_m": self.handle_length_m,
            "friction": self.friction,
            "speed": self.speed,
            "bout_work_s": self.bout_work_s,
            "bout_rest_s": self.bout_rest_s,
            "tempo_jitter": self.tempo_jitter,
            "amplitude_jitter": self.amplitude_jitter,
            **self.task_params,
        }


def tool_params(task: TaskName, **overrides: float | None) -> ToolParams:
    """The task's default tool with ``overrides`` (None values are ignored); refuses nonsense."""
    if task not in tasks.TASKS:
        raise ToolError(f"unknown task {task!r}; choose one of {', '.join(tasks.names())}")
    t = tasks.get(task)
    data = {**t.tool, **{k: v for k, v in overrides.items() if v is not None}}
    own = {k: data.pop(k) for k in list(data) if k not in ToolParams.model_fields}
    try:
        if t.own_tool is not None:
            data["task_params"] = t.own_tool(**own).model_dump()
        elif own:
            known = ", ".join(k for k in ToolParams.model_fields if k != "task_params")
            raise ToolError(f"invalid tool: {', '.join(sorted(own))}: not a parameter of the {task}'s tool (it has: {known})")
        return ToolParams(**data)
    except ValidationError as err:
        parts = [f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in err.errors()]
        raise ToolError("invalid tool: " + "; ".join(parts)) from None


@dataclass(frozen=True)
class Scene:
    """A compiled model and what the simulator needs to know about it."""

    model: object  # mujoco.MjModel
    task: TaskName
    tool: ToolParams
    hand_quat: np.ndarray  # orientation of the arm/hand in the world (w, x, y, z)
    hand_pos: np.ndarray  # start position of the arm, world (m)
    handle_axis_tool: np.ndarray  # the handle's axis in the tool frame
    handle_span_m: tuple[float, float]  # where the handle starts and ends along that axis (m)
    hand: hands.SimHandModel  # the simulated hand
    grip_point_hand: np.ndarray  # where the handle's axis crosses the palm, hand frame (m)


def build_scene(task: TaskName, tool: ToolParams, hand: HandName | None = None, hand_settings: object = None) -> Scene:
    """Compile ``hand`` (default: the project's) with ``tool`` for ``task``; ``hand_settings``: the
    hand's own settings (its ``settings()``; None: its defaults)."""
    import mujoco

    the_hand = hands.get(hand or hands.default())
    spec = the_hand.spec(hand_settings)
    r = tool.handle_radius_m
    m_head = tool.mass_kg * tool.head_fraction
    m_handle = tool.mass_kg - m_head
    GEOM = mujoco.mjtGeom
    # explicit: geoms added through the spec take the hand's default class (which never self-collides)
    contact = dict(
        condim=4, solref=[0.005, 1.0], solimp=[0.9, 0.95, 0.001, 0.5, 2.0], contype=1, conaffinity=1, **the_hand.tool_contact
    )
    grip_point = the_hand.grip_point_hand

    the_task = tasks.get(task)
    hand_quat, (y_lo, y_hi), on_floor = the_task.layout(tool)
    hand_pos = np.array([0.0, 0.0, 0.8])
    grip_world = hand_pos + _rotate(hand_quat, grip_point)
    if on_floor:
        # lower the hand until the head's bottom rests on the floor
        head_centre_tool = np.array([0.0, y_hi, 0.0])
        head_world = grip_world + _rotate(hand_quat, head_centre_tool)
        head_half_h = 0.02
        drop = head_world[2] - head_half_h + 0.002
        hand_pos = hand_pos - np.array([0.0, 0.0, drop])
        grip_world = grip_world - np.array([0.0, 0.0, drop])
    arm = spec.body("arm")  # the mocap arm
    arm.pos, arm.quat = hand_pos, hand_quat
    hand_body = spec.body("hand")
    hand_body.pos, hand_body.quat = hand_pos, hand_quat

    body = spec.worldbody.add_body(name="tool", pos=grip_world, quat=hand_quat)
    body.add_freejoint(name="tool_free")
    cyl_q = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]  # the cylinder's axis (z) along the tool's y
    body.add_geom(
        name="handle",
        type=GEOM.mjGEOM_CAPSULE,
        size=[r, (y_hi - y_lo) / 2 - r, 0],
        pos=[0, (y_hi + y_lo) / 2, 0],
        quat=cyl_q,
        mass=m_handle,
        friction=[tool.grip_friction, 0.01, 0.001],
        rgba=[0.55, 0.35, 0.2, 1],
        **contact,
    )
    body.add_site(name="tool_frame", pos=[0, 0, 0])
    the_task.build(spec, body, tool, grip_world, hand_quat, (y_lo, y_hi), contact)
    # holds the tool in place while the fingers close; switched off to release it into the grasp
    place = spec.add_equality(
        name="placement", type=mujoco.mjtEq.mjEQ_WELD, name1="hand", name2="tool", objtype=mujoco.mjtObj.mjOBJ_BODY
    )
    the_hand.placement_weld(place)
    model = spec.compile()
    return Scene(
        model=model,
        task=task,
        tool=tool,
        hand_quat=hand_quat,
        hand_pos=hand_pos,
        handle_axis_tool=np.array([0.0, 1.0, 0.0]),
        handle_span_m=(y_lo, y_hi),
        hand=the_hand,
        grip_point_hand=grip_point,
    )
