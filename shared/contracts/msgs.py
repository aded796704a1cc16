"""Every message on the bus: pydantic v2 models, frozen, strict, every field described.

Each type carries a versioned schema name (``SCHEMA``, its major) and a minor version (``MINOR``);
:mod:`grasp_stabilizer.shared.contracts.codec` writes both beside the data and checks them first on
decode. A field added or changed bumps the version (docs/design.md, "Versioned contracts";
tests/unit/test_contract_versions.py compares every type with shared/contracts/schemas.json).
Arrays travel as lists of floats, validated for finiteness (and, where the size is fixed by the
hand, by the receiver against its config). Units are in the
field names: SI on the raw driver link (``_m``, ``_n``), model units on the hand state.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from grasp_stabilizer.shared.contracts.grip import GripClassifier

#: Every vector on the bus; bounded so that a hostile payload cannot make a receiver allocate
#: without limit (the largest real one is a model's 130 outputs).
MAX_VECTOR = 4096
FloatList = Annotated[list[float], Field(max_length=MAX_VECTOR)]


class Message(BaseModel):
    """Base of every bus message."""

    # allow_inf_nan=False: every float anywhere in a message (in lists and maps too) must be finite,
    # NaN never reaches the hand; checked in pydantic's core, not by a Python validator per field
    # (which cost a HandState's decode 3x its time on the optimizer's hot path)
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, allow_inf_nan=False)
    #: ``<name>/<major>``: a reader refuses another name or major (codec.py)
    SCHEMA: ClassVar[str] = ""
    #: The minor version: bumped by every optional field added; a reader reads a newer one,
    #: ignoring (and counting) the fields it does not know. The snapshot test keeps it honest.
    MINOR: ClassVar[int] = 0


class Reply(Message):
    """Base of every answer to a request: whether it was carried out, and why not. Each reply type
    says in its docstring what ``ok`` means for its request."""

    ok: bool = Field(..., description="Whether the request was carried out (each reply type says what that means).")
    error: str = Field("", description="Why not, when not ok.")


# --- the driver link (hand_io <-> sim_hand or a hardware bridge) ----------------------------------
class RawSensorsMsg(Message):
    """One reading of the hand's sensors, SI units, as a driver publishes it."""

    SCHEMA: ClassVar[str] = "grasp.RawSensors/1"
    step: int = Field(..., ge=0, description="Control step of the hand this reading ends.")
    episode: int = Field(0, ge=0, description="Increments when the hand is re-grasped (sim reset): l_target_0 may change.")
    hand_time_s: float = Field(..., ge=0, description="The hand's own clock, s.")
    muscle_length_m: FloatList = Field(..., description="Muscle lengths l, m.")
    muscle_velocity_m_s: FloatList = Field(..., description="Muscle length velocities l_dot, m/s.")
    muscle_tension_n: FloatList = Field(..., description="Muscle tensions F, N, pulling positive.")
    loadcell_n: FloatList = Field(..., description="Load cells C, N: fingertips, then palm zones.")


class TargetsMsg(Message):
    """Actuator targets from hand_io to the driver: held from ``step`` to ``step + 1``."""

    SCHEMA: ClassVar[str] = "grasp.Targets/1"
    step: int = Field(..., ge=0, description="The step these targets answer (the reading's step).")
    target_length_m: FloatList = Field(..., description="Target muscle lengths, m.")


class InfoQuery(Message):
    """Ask a driver for its :class:`DriverInfo` (``hand/raw/info``)."""

    SCHEMA: ClassVar[str] = "grasp.InfoQuery/1"


class DriverInfo(Message):
    """What a driver tells hand_io at connect (reply on ``hand/raw/info``)."""

    SCHEMA: ClassVar[str] = "grasp.DriverInfo/1"
    driver: str = Field(..., description="Which driver: 'sim' or a hardware bridge's name.")
    min_length_m: FloatList = Field(..., description="Shortest target length per muscle, m.")
    max_length_m: FloatList = Field(..., description="Longest target length per muscle, m.")
    max_tension_n: FloatList = Field(..., description="Tension limit per muscle, N.")
    n_loadcells: int = Field(..., ge=1, description="Number of load cells.")
    rate_hz: float = Field(
        ..., gt=0, description="The rate the driver reads at, Hz: the control rate, or the sensors' (control.sensor_rate_hz)."
    )
    clock: Literal["lockstep", "realtime"] = Field(..., description="How the driver's time advances.")
    grasp_posture_m: FloatList = Field(..., description="The tool's feedforward posture l_target_0, m.")
    step: int = Field(..., ge=0, description="Step of the newest reading.")
    # added after the first bridges: optional, so a DriverInfo/1 without them still decodes
    channel_names: list[str] = Field(
        default_factory=list, description="The name of each channel (muscle or muscle group) of u, in order; empty: unnamed."
    )
    loadcell_names: list[str] = Field(default_factory=list, description="The name of each load cell, in order; empty: unnamed.")
    target_length_m: FloatList = Field(
        default_factory=list,
        description="The targets the driver holds now, m (the last it was written); empty: none yet (it holds "
        "the grasp posture) or not told. A hand-IO that (re)binds resumes from them, so a restart of hand-IO or "
        "of the link never jumps the hand back to the grasp posture.",
    )


# --- the hand as the controllers see it ---------------------------------------------------------
Mode = Literal["hold", "search", "stabilize"]


class HandState(Message):
    """The hand's state in model units, published by hand_io once per control step."""

    SCHEMA: ClassVar[str] = "grasp.HandState/1"
    step: int = Field(..., ge=0, description="Control step index; a command answering it names it.")
    hand_time_s: float = Field(..., ge=0, description="The hand's clock, s.")
    s: FloatList = Field(..., description="Contact state (F [N/200], C [N/10]).")
    i: FloatList = Field(..., description="Control state (l [mm/10], l_dot [mm/10/s]).")
    u_applied: FloatList = Field(..., description="The command in effect from this step to the next, model units.")
    mode: Mode = Field(..., description="Which controller hand_io listens to.")
    controller: str = Field(
        "", description="The active controller (the only one whose command for this step counts); empty in hold."
    )
    s_keep: FloatList | None = Field(None, description="The captured contact state to keep, model units; None before capture.")
    keep_id: int = Field(0, ge=0, description="Increments on every s_keep capture: a new trial for the controllers.")
    episode: int = Field(0, ge=0, description="The driver's grasp episode (increments when the hand re-grasps).")
    lockstep: bool = Field(
        False,
        description="The hand advances only when answered (lockstep clock): a controller may take its time, deterministically.",
    )
    reading: int | None = Field(
        None,
        ge=0,
        description="The driver's reading this state ends on (its step counter; with the sensors faster than the "
        "control rate, control.sensor_rate_hz, several readings make one control step). None: the same as step.",
    )
    sent_s: float | None = Field(
        None, description="When hand_io published it, s on the wall clock (UNIX time): the start of the state's age."
    )
    held: bool = Field(
        False,
        description="The period ending at this state ran on a held command: none came for the state before in time "
        "(a deadline miss; real time).",
    )
    reflex_mm: float = Field(
        0.0, ge=0, description="hand_io's reflex squeeze on top of u_applied at this reading, mm (common to every channel)."
    )
    cmd_age_ms: float | None = Field(
        None,
        description="Age of the command that drove the period ending at this state when hand_io applied it (wrote it to "
        "the hand), from when it was made, ms (wall clock; None: no command drove it).",
    )


class Command(Message):
    """A controller's command for the next step, in model units (difference from l_target_0)."""

    SCHEMA: ClassVar[str] = "grasp.Command/1"
    step: int = Field(..., ge=0, description="The HandState step this command answers.")
    controller: str = Field(..., min_length=1, description="Who sends it: must be hand_io's active controller.")
    u: FloatList = Field(..., description="u[t+1], model units (mm/10 from l_target_0).")
    model_version: str = Field("", description="Version of the model that produced it (optimizer).")
    made_s: float | None = Field(
        None, description="When it was made (published), s on the wall clock (UNIX time): the state's age is made_s - sent_s."
    )
    reflex_ref_n: float | None = Field(
        None,
        ge=0,
        description="For hand_io's reflex (docs/design.md, 'The reflex at the sensors' rate'): the summed load-cell force the "
        "model expects until the next command, N. Every reading that falls short of it squeezes extra, within the "
        "reflex's own limits (hand_io.reflex). None: no reflex from this command.",
    )
    reflex_gain_mm_per_n: float = Field(
        0.0, ge=0, description="The reflex's extra squeeze per N of shortfall, mm (clamped to hand_io.reflex.max_gain_mm_per_n)."
    )
    reflex_mm: float = Field(
        0.0, ge=0, description="The controller's own reflex squeeze inside u, mm (for the record: the reflex's latency)."
    )


class ReflexRecord(Message):
    """hand_io's record of a reflex squeeze going out (``hand/reflex``): whenever the reflex's share of
    the command in effect rises, from hand_io's own reflex at a reading or from a controller's command.
    The trial harness measures the reflex's latency from these (docs/holding.md)."""

    SCHEMA: ClassVar[str] = "grasp.ReflexRecord/1"
    step: int = Field(..., ge=0, description="The control step it went out in (the last HandState's).")
    reading: int = Field(
        ..., ge=0, description="The driver reading it answers (hand_io's reflex) or the last one in (a controller's)."
    )
    at_s: float = Field(..., description="When the targets carrying it went to the hand, s on the wall clock (UNIX time).")
    reflex_mm: float = Field(..., ge=0, description="The reflex squeeze now in the targets, mm (common to every channel).")
    source: Literal["hand_io", "controller"] = Field(
        ..., description="Whose reflex: hand_io's rule at a reading, or the controller's."
    )
    shortfall_n: float | None = Field(
        None, description="hand_io's reflex: how far the reading fell below the expected load-cell force, N."
    )


class ControlRequest(Message):
    """A request to hand_io's ``hand/control`` queryable."""

    SCHEMA: ClassVar[str] = "grasp.ControlRequest/1"
    op: Literal["set_mode", "capture_keep", "status"] = Field(..., description="What to do.")
    mode: Mode | None = Field(None, description="For set_mode: the new mode.")
    controller: str | None = Field(None, description="For set_mode: the controller to listen to.")
    keep_s: float = Field(1.0, gt=0, le=30, description="For capture_keep: seconds to average s over.")


class ControlReply(Reply):
    """hand_io's answer: the state of arbitration and the counters."""

    SCHEMA: ClassVar[str] = "grasp.ControlReply/1"
    mode: Mode = Field(..., description="Current mode.")
    controller: str = Field("", description="Current active controller.")
    step: int = Field(..., ge=0, description="Current step.")
    keep_id: int = Field(0, ge=0, description="Current s_keep capture counter.")
    s_keep: FloatList | None = Field(None, description="Current s_keep.")
    reading: int | None = Field(
        None, ge=0, description="The driver reading of the current step (the sensors faster than the control rate: step x k)."
    )
    counters: dict[str, int] = Field(
        default_factory=dict,
        description="Since the last set_mode: accepted, clamped, rate_limited, refused:<reason>, missed, watchdog. Since start: reading:<reason> (refused readings), driver:<event> (lost, back, restart, refused), dropped:<key>:<reason> (undecodable messages), ignored_field:<key>:<field> (fields of a newer minor version, read without), unserved_retry:<key> (a query nobody answered, sent again), callback_error:<key>, loop_error.",
    )
    latency_median_ms: float | None = Field(
        None,
        description="State published -> accepted command received, median over the last 10,000 accepted commands since the last set_mode, ms.",
    )
    latency_p99_ms: float | None = Field(None, description="The same, 99th percentile, ms.")
    latency_samples: int = Field(0, ge=0, description="Commands the latency figures are over.")
    u_applied: FloatList = Field(
        default_factory=list, description="The command in effect now, model units (u = 0: the grasp posture)."
    )
    driver_present: bool = Field(
        True, description="Whether a driver that fits the hand is publishing readings now (false: gone silent, or refused)."
    )
    driver: str = Field("", description="The driver's name, from its DriverInfo.")
    driver_error: str = Field(
        "",
        description="Why the driver is not in use, when driver_present is false (silence, or the DriverInfo field that does not fit).",
    )


class HandEvent(Message):
    """Something safety-relevant happened at hand_io (watchdog, refusals), published once per kind."""

    SCHEMA: ClassVar[str] = "grasp.HandEvent/1"
    step: int = Field(..., ge=0, description="Step at which it happened.")
    kind: str = Field(
        ...,
        description="watchdog | refused:<reason> | decode:<reason> | reading:<reason> | driver_lost | driver_back | driver_restart | driver_refused | loop_error.",
    )
    detail: str = Field("", description="Human-readable detail.")


# --- the simulator's own control ------------------------------------------------------------------
class SimRequest(Message):
    """A request to sim_hand's ``sim/control`` queryable."""

    SCHEMA: ClassVar[str] = "grasp.SimRequest/1"
    op: Literal["reset", "start_task", "truth"] = Field(..., description="reset: new grasp; start_task; truth: ground truth.")
    task: str | None = Field(
        None,
        min_length=1,
        max_length=64,
        description="For reset: a task registered in the simulator (hammer, vacuum, broom, plug-ins); it refuses an unknown one.",
    )
    seed: int | None = Field(None, description="For reset: the seed.")
    tool: dict[str, float] = Field(default_factory=dict, description="For reset: tool overrides (ToolParams fields).")
    at_step: int | None = Field(
        None, ge=0, description="For start_task: start when the hand reaches this step (deterministic in lockstep); None: now."
    )


class SimReply(Reply):
    """sim_hand's answer, with ground truth the real robot never has."""

    SCHEMA: ClassVar[str] = "grasp.SimReply/1"
    step: int = Field(..., ge=0, description="The hand's current step.")
    task: str = Field(..., description="Current task.")
    episode: int = Field(0, ge=0, description="Current grasp episode.")
    tool_slide_mm: float = Field(0.0, description="Tool slide along the handle since the grasp, mm.")
    tool_rot_deg: float = Field(0.0, description="Tool rotation since the grasp, deg.")
    released_at_s: float | None = Field(None, description="When the tool left the hand, s after the task start.")
    tool: dict[str, float] = Field(default_factory=dict, description="The resolved tool parameters.")


class SimTruth(Message):
    """Ground truth of the simulated hand at a step (published with that step's reading)."""

    SCHEMA: ClassVar[str] = "grasp.SimTruth/1"
    step: int = Field(..., ge=0, description="The reading's step.")
    episode: int = Field(..., ge=0, description="The grasp episode.")
    tool_slide_mm: float = Field(..., description="Tool slide along the handle since the grasp, mm.")
    tool_rot_deg: float = Field(..., description="Tool rotation since the grasp, deg.")
    released_at_s: float | None = Field(None, description="When the tool left the hand, s after the task start.")
    phase_rad: float | None = Field(
        None, ge=0, description="The task motion's phase at this reading, radians in [0, 2 pi); None before the task starts."
    )
    error: str = Field("", description="Non-empty when the simulation failed at this step (diverged): the trial is lost.")
    load_n: FloatList = Field(
        default_factory=list,
        description="The tool's load on the hand (|net force of the hand's contacts on the tool|) within the period this reading ends, sampled every load_dt_s, N; empty when not recorded.",
    )
    tension_n: FloatList = Field(
        default_factory=list, description="The summed muscle tension at the same samples (no sensor noise), N."
    )
    load_dt_s: float = Field(0.0, ge=0, description="The interval between those samples, s (0: not recorded).")
    sample_t_s: FloatList = Field(default_factory=list, description="The hand's clock at the tool's pose samples below, s.")
    slide_samples_mm: FloatList = Field(
        default_factory=list, description="The tool's slide at the load samples' instants, mm (the slip's speed at 80 Hz)."
    )
    rot_samples_deg: FloatList = Field(default_factory=list, description="The tool's turn at the same instants, deg.")
    hand_time_s: float | None = Field(None, ge=0, description="The hand's clock at the reading, s.")
    sent_s: float | None = Field(
        None, description="When the reading went out, s on the wall clock (UNIX time): the samples' instants on the wall clock."
    )
    arm_path_m: float = Field(0.0, ge=0, description="The arm's (wrist's) path since the task started, m: the task's work.")
    stroke_scale: float = Field(
        1.0, gt=0, description="The scale of the arm's next drawn stroke (x its planned amplitude): below 1 when slowed."
    )


class ArmPlan(Message):
    """The arm's planned motion ahead (``arm/plan``), published by whoever moves the arm (the
    simulated task, or a real robot's arm controller through its bridge) once per control step,
    before or with that step's reading. Row k describes the control period that starts k periods
    after the reading of ``step`` (row 0: from that reading to the next). Only what the robot
    knows in advance: its own plan, nothing of the tool. docs/bridge.md has the contract."""

    SCHEMA: ClassVar[str] = "grasp.ArmPlan/1"
    step: int = Field(..., ge=0, description="The reading (control step) the plan starts at.")
    episode: int = Field(0, ge=0, description="The grasp episode (as the raw readings').")
    hand_time_s: float = Field(..., ge=0, description="The hand's clock at that reading, s.")
    period_s: float = Field(..., gt=0, description="The control period each row covers, s.")
    features: list[str] = Field(
        ..., min_length=1, max_length=16, description="The name (with its unit) of each column, e.g. amplitude_m, offset_m."
    )
    values: FloatList = Field(..., description="The rows, flattened row-major: len = rows x len(features).")

    @model_validator(mode="after")
    def _whole_rows(self) -> "ArmPlan":
        if len(self.values) % len(self.features):
            raise ValueError(f"values ({len(self.values)}) are not whole rows of {len(self.features)} features")
        return self

    @property
    def rows(self) -> int:
        return len(self.values) // len(self.features)


# --- search collection ------------------------------------------------------------------------------
class CollectRequest(Message):
    """Ask the search collector to run a random search through hand_io and record it."""

    SCHEMA: ClassVar[str] = "grasp.CollectRequest/1"
    steps: int = Field(..., ge=1, le=1_000_000, description="Control steps to record.")
    mode: Literal["variable", "constant"] = Field("variable", description="Variable or Constant Search.")
    seed: int = Field(0, description="Seed of the search.")
    tool: str = Field("", description="Name of the tool in hand (metadata).")
    dataset_id: str = Field("", description="Id to record under; empty: assigned.")
    resume: bool = Field(
        False,
        description="Go on with an unfinished recording of this id (new parts after the old ones) until it holds `steps` rows.",
    )
    during_task: bool = Field(
        False,
        description="The tool is in use (the task motion runs): search in the narrower range search.task_u_min..task_u_max, and end the recording when the grip is lost (summed load cells below search.release_fraction of their start), so that a re-grasp follows and no window spans it.",
    )


class CollectReply(Reply):
    """The collector's answer: the dataset id, and whether it started. ``ok``: the collection started."""

    SCHEMA: ClassVar[str] = "grasp.CollectReply/1"
    dataset_id: str = Field("", description="Where the data goes.")


class Progress(Message):
    """Progress of a long job (collection or training)."""

    SCHEMA: ClassVar[str] = "grasp.Progress/1"
    job: str = Field(..., description="Dataset id or training run id.")
    done: int = Field(..., ge=0, description="Steps or epochs done.")
    total: int = Field(..., ge=0, description="Steps or epochs in all.")
    finished: bool = Field(False, description="The job ended (see error).")
    error: str = Field("", description="Why it failed, if it did.")
    train_loss: float | None = Field(None, description="Training L_origin at this epoch.")
    test_loss: float | None = Field(None, description="Test L_origin at this epoch.")
    result: str = Field("", description="What the job produced (model version).")
    written: int = Field(
        0, ge=0, description="Collection: rows in whole parts on disk (a crash loses at most the rows after these)."
    )


class DatasetQuery(Message):
    """List datasets (empty id) or fetch one (``dataset/get``)."""

    SCHEMA: ClassVar[str] = "grasp.DatasetQuery/1"
    dataset_id: str = Field("", description="Which dataset; empty lists them all.")


class DatasetReply(Reply):
    """Datasets known to the collector, or one dataset's Parquet bytes. ``ok``: the dataset was found."""

    SCHEMA: ClassVar[str] = "grasp.DatasetReply/1"
    ids: list[str] = Field(default_factory=list, description="For a listing: every dataset id.")
    rows: int = Field(0, ge=0, description="Rows of the fetched dataset.")
    parquet: bytes = Field(b"", description="The dataset file (Parquet), for a fetch.")


# --- training and models ------------------------------------------------------------------------------
class TrainRequest(Message):
    """Start training on datasets."""

    SCHEMA: ClassVar[str] = "grasp.TrainRequest/1"
    dataset_ids: list[str] = Field(..., min_length=1, description="Datasets to train on (their episodes).")
    epochs: int | None = Field(None, ge=1, description="Override of train.epochs.")
    seed: int | None = Field(None, description="Seed of initialisation and shuffling; None: train.seed of the trainer's config.")
    plan_features: list[str] | None = Field(
        None,
        max_length=16,
        description="Train a motion-aware model on these features of the arm's plan (as recorded with the datasets); None: model.plan_features of the trainer's config.",
    )


class TrainReply(Reply):
    """The trainer's answer to a start request. ``ok``: training started (``error``: an unknown dataset, too short)."""

    SCHEMA: ClassVar[str] = "grasp.TrainReply/1"
    run_id: str = Field("", description="Id of the run; progress is published under it.")


class FinetuneRequest(Message):
    """Fine-tune a model on a rolling window of the task's own steps (``train/finetune``, online
    adaptation): the newest ``holdout_steps`` are held out and the fine-tuned model is kept only
    if it predicts them better than ``base_version``. Rows are consecutive steps, oldest first."""

    SCHEMA: ClassVar[str] = "grasp.FinetuneRequest/1"
    base_version: str = Field(..., min_length=1, description="The model in use, fine-tuned from.")
    s: list[FloatList] = Field(..., min_length=1, description="Contact states of the window, model units.")
    i: list[FloatList] = Field(..., min_length=1, description="Control states of the window, model units.")
    u: list[FloatList] = Field(
        ..., min_length=1, description="u_applied of each step (in effect from it to the next), model units."
    )
    seed: int = Field(0, ge=0, description="Seed of the fine-tune's shuffling (the same window and seed give the same model).")
    holdout_steps: int | None = Field(
        None, ge=11, description="Newest steps held out for validation; None: adapt.holdout_steps of the trainer."
    )


class FinetuneReply(Reply):
    """The outcome of a fine-tune: the new version and its artifact if accepted, both held-out errors either way. ``ok``: the fine-tune ran, whether its model was accepted or not."""

    SCHEMA: ClassVar[str] = "grasp.FinetuneReply/1"
    accepted: bool = Field(False, description="The new model predicts the held-out steps better than the base (by adapt.margin).")
    version: str = Field("", description="The new model's version (accepted only; stored and served on model/get).")
    artifact: bytes = Field(b"", description="The new model's safetensors file (accepted only).")
    base_error: float | None = Field(None, description="L_origin of the base model on the held-out steps, model units^2.")
    new_error: float | None = Field(None, description="L_origin of the fine-tuned model on them, model units^2.")
    seconds: float = Field(0.0, ge=0, description="Wall time of the fine-tune, s.")


class ModelAnnouncement(Message):
    """A new model version exists (published on ``model/announce``)."""

    SCHEMA: ClassVar[str] = "grasp.ModelAnnouncement/1"
    version: str = Field(..., min_length=1, description="Model version.")
    data_id: str = Field(..., description="Datasets it was trained on.")
    test_loss: float = Field(..., description="Final test L_origin.")


class ModelQuery(Message):
    """Fetch a model by version, or ``latest``."""

    SCHEMA: ClassVar[str] = "grasp.ModelQuery/1"
    version: str = Field("latest", description="A version, or 'latest'.")


class ModelReply(Reply):
    """A model artifact: safetensors bytes with the JSON header inside. ``ok``: the model was found."""

    SCHEMA: ClassVar[str] = "grasp.ModelReply/1"
    version: str = Field("", description="The version sent.")
    artifact: bytes = Field(b"", description="The safetensors file.")


class OptimizerQuery(Message):
    """Ask the optimizer for its status (``optimizer/status``)."""

    SCHEMA: ClassVar[str] = "grasp.OptimizerQuery/1"


def _registered(name: str | None) -> str | None:
    """An algorithm name must be a registered controller (shared.controllers; plug-ins included)."""
    from grasp_stabilizer.shared.contracts import controllers

    if name is not None and name not in controllers.REGISTRY:
        raise ValueError(f"unknown algorithm {name!r}; registered: {', '.join(controllers.names())}")
    return name


Algorithm = Annotated[str, Field(min_length=1, max_length=64), AfterValidator(_registered)]


class OptimizerControl(Message):
    """Configure the optimizer (``optimizer/control``): which algorithm commands, over which model,
    from which seed. Takes effect at the next trial (the next ``s_keep`` capture); a model that is
    not loaded yet is fetched in the background: wait until the status names it."""

    SCHEMA: ClassVar[str] = "grasp.OptimizerControl/1"
    algorithm: Algorithm | None = Field(
        None,
        description="A registered controller (shared.controllers: feedforward, stabilizer, reactive, mppi, plug-ins); None: unchanged.",
    )
    model_version: str | None = Field(None, min_length=1, description="Model to use (a version or 'latest'); None: unchanged.")
    seed: int | None = Field(None, ge=0, description="Seed of the candidates' noise, re-applied at every trial; None: unchanged.")
    settings: dict[str, float | FloatList] | None = Field(
        None,
        description="Config overrides the controller is built under (a condition's parameter, e.g. {'controllers.firm.squeeze_mm': 2.5} for firm:2.5; a list for a per-channel setting, e.g. controllers.firm-shaped.levels_mm); None: unchanged, {}: none.",
    )
    grip_classifier: GripClassifier | None = Field(
        None,
        description="The grip forecast's classifier for this algorithm over this model, calibrated on tracked trials of it "
        "(lab: Harness.calibrate); it replaces the model's own for the model and its fine-tunes. A request that names an "
        "algorithm or a model without one drops it (back to the model's own); None otherwise: unchanged.",
    )


class OptimizerReply(Reply):
    """The optimizer's status."""

    SCHEMA: ClassVar[str] = "grasp.OptimizerReply/1"
    ok: bool = Field(True, description="Whether a control request was carried out (a status reply: true).")
    error: str = Field("", description="Why not; or the last model that failed to load.")
    model_version: str = Field("", description="The model in use; empty before one is loaded.")
    algorithm: Algorithm = Field("stabilizer", description="Which algorithm commands.")
    seed: int = Field(0, ge=0, description="The seed re-applied at every trial.")
    steps: int = Field(0, ge=0, description="Commands sent.")
    skipped: int = Field(0, ge=0, description="Stale states skipped.")
    refused_models: int = Field(0, ge=0, description="Models refused (bad header or file).")
    adapt_swaps: int = Field(0, ge=0, description="Online adaptation: fine-tuned models swapped in (since start).")
    adapt_refused: int = Field(
        0, ge=0, description="Online adaptation: fine-tunes refused (no better on the held-out steps) or failed."
    )
    hands: list[str] = Field(
        default_factory=list, description="Every hand this optimizer serves (hand_id); the figures above are this hand's."
    )
    step_errors: int = Field(
        0,
        ge=0,
        description="Steps of this hand that got no command: its state was refused or its controller raised (the others' go on).",
    )
    ticks: int = Field(0, ge=0, description="The worker's ticks so far, over every hand it serves (each steps a batch of hands).")
    batch_steps: int = Field(0, ge=0, description="Hand-steps those ticks computed, over every hand (/ ticks: the mean batch).")
    search_s: float = Field(
        0.0,
        ge=0,
        description="Thread CPU seconds the ticks spent computing the steps (the controllers' search), over every hand.",
    )


class OptimizerStats(Message):
    """Per-step figures of the optimizer."""

    SCHEMA: ClassVar[str] = "grasp.OptimizerStats/1"
    step: int = Field(..., ge=0, description="The state step optimised.")
    latency_ms: float = Field(..., ge=0, description="State received -> command published, ms.")
    opt_ms: float = Field(..., ge=0, description="The optimisation itself, ms.")
    l_opt: float | None = Field(
        ..., description="L_opt of the chosen sequence; None for a controller without a model (reactive)."
    )
    algorithm: Algorithm = Field("stabilizer", description="Which algorithm produced the command.")
    skipped: int = Field(0, ge=0, description="Stale states skipped so far (latest-value semantics).")
    model_version: str = Field("", description="The model in use.")
    pred_error_1: float | None = Field(
        None,
        ge=0,
        description="The model's error predicting this state from the state 1 step back under the commands applied, RMS over s, model units; None without a model or history.",
    )
    pred_error_T: float | None = Field(
        None, ge=0, description="The same, predicting this state T steps ahead (from the state T steps back)."
    )
    batch_hands: int = Field(
        1, ge=1, description="How many hands' steps shared this step's computation (one optimizer serving several hands)."
    )
    plan_fallback: bool | None = Field(
        None,
        description="For a controller that takes the arm's plan: whether this step ran without a fresh one (none came in time, or it was refused); None for the others.",
    )


class GripForecast(Message):
    """What the optimizer's model predicts of the grip over the plan's horizon under the commands
    it just chose (``grip/forecast``, once per control step, after the command): the holding
    quantities (shared/contracts/holding.py) per step ahead, and whether the grip holds: the call of
    a classifier fitted on the ground truth of the model's own recordings where they carried one,
    else whether the quantities stay inside the range they moved in there (docs/holding.md). What a robot's arm controller may subscribe to, to slow a stroke the grip
    will not survive: docs/bridge.md has the contract."""

    SCHEMA: ClassVar[str] = "grasp.GripForecast/1"
    step: int = Field(..., ge=0, description="The state step the forecast starts from (row k: k+1 periods after it).")
    hand_time_s: float = Field(..., ge=0, description="The hand's clock at that state, s.")
    period_s: float = Field(..., gt=0, description="The control period each row covers, s.")
    model_version: str = Field(..., description="The model that made it.")
    quantities: list[str] = Field(
        ..., min_length=1, max_length=16, description="The name (with its unit) of each column: cop_along_mm, net_x_n, ..."
    )
    values: FloatList = Field(..., description="Predicted holding quantities, rows x quantities, flattened row-major.")
    deviation: FloatList = Field(
        ..., description="The linear ones (all but cop_along_mm) minus s_keep's, rows x (quantities - 1), flattened."
    )
    band: FloatList | None = Field(
        None,
        description="The calibrated range of that deviation, (low, high) per linear quantity, flattened; None: uncalibrated.",
    )
    margin: float | None = Field(
        None, description="The largest share of the band the forecast uses (0 at the grasp's, 1 on an edge); None: uncalibrated."
    )
    features: FloatList = Field(
        default_factory=list,
        description="The classifier's inputs at this step (shared/contracts/grip.py ALL_FEATURES, in order), whether or "
        "not there is a classifier: what a calibration on tracked trials fits one from.",
    )
    p_slip: float | None = Field(
        None,
        ge=0,
        le=1,
        description="The probability that the grip will not hold over the horizon, from the classifier: one calibrated "
        "on tracked trials of the controller, else the model's (fitted on its recordings' ground truth); None: neither.",
    )
    holds: bool | None = Field(
        None,
        description="Whether the grip holds over the horizon: p_slip < optimizer.forecast_warn_p (0.5) where there is a "
        "classifier, else the forecast stays inside the band (margin <= 1: a grip like those recorded); None: uncalibrated.",
    )

    @model_validator(mode="after")
    def _whole_rows(self) -> "GripForecast":
        n = len(self.quantities)
        if len(self.values) % n or len(self.deviation) != len(self.values) // n * (n - 1):
            raise ValueError(
                f"values ({len(self.values)}) and deviation ({len(self.deviation)}) are not whole rows of {n} quantities"
            )
        return self


ALL_MESSAGES: tuple[type[Message], ...] = (
    RawSensorsMsg,
    TargetsMsg,
    InfoQuery,
    DriverInfo,
    HandState,
    Command,
    ControlRequest,
    ControlReply,
    HandEvent,
    ReflexRecord,
    SimRequest,
    SimReply,
    SimTruth,
    ArmPlan,
    CollectRequest,
    CollectReply,
    Progress,
    DatasetQuery,
    DatasetReply,
    TrainRequest,
    TrainReply,
    FinetuneRequest,
    FinetuneReply,
    ModelAnnouncement,
    ModelQuery,
    ModelReply,
    OptimizerQuery,
    OptimizerControl,
    OptimizerReply,
    OptimizerStats,
    GripForecast,
)
