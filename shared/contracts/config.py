"""Configuration: pydantic models whose defaults are exactly the paper's parameters.

Every parameter of docs/method.md lives here, once. Values that cross a boundary carry their unit in
the field name (``u_min_mm``); the model-unit form is a derived property (``u_min``). Choices
the paper leaves open are marked "(choice)" in the field description.

A config is loaded from an optional JSON file plus ``section.field=value`` overrides
(:func:`load_config`; the overrides set and moved settings refused by :mod:`.overrides`); an
out-of-range value is refused with a :class:`ConfigError` that names the field.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from grasp_stabilizer.shared.contracts import units
from grasp_stabilizer.shared.contracts.errors import ConfigError
from grasp_stabilizer.shared.contracts.holding import check_layout
from grasp_stabilizer.shared.contracts.overrides import config_tree
from grasp_stabilizer.shared.contracts.transport import LEASE_S


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)


class HandDims(_Section):
    """Sizes of the hand's signals (paper §II): 4 muscles, 4 tensions, 9 load cells."""

    n_muscles: int = Field(4, ge=1, le=64, description="Controlled muscles (tendons): the size of u.")
    n_loadcells: int = Field(9, ge=1, le=256, description="Load cells C: five fingertips and four palm zones.")
    loadcell_pos_mm: list[tuple[float, float, float]] | None = Field(
        None,
        description="Each load cell's place at the grasp, hand frame, mm from the grip point (palm +x, fingers +z, "
        "handle axis y): what the holding quantities are computed from (shared/contracts/holding.py). "
        "A simulated hand's preset gives it; none: no holding quantities.",
    )

    @model_validator(mode="after")
    def _layout_fits(self) -> "HandDims":
        check_layout(self.loadcell_pos_mm, self.n_loadcells)
        return self

    @property
    def contact_dim(self) -> int:
        """Size of the contact state s = (F, C): one tension per muscle plus the load cells."""
        return self.n_muscles + self.n_loadcells

    @property
    def control_dim(self) -> int:
        """Size of the control state i = (l, l_dot)."""
        return 2 * self.n_muscles


class LimitsConfig(_Section):
    """Range of the control input u, the target muscle length relative to l_target_0."""

    u_min_mm: float = Field(-5.0, description="Lowest target length difference, mm (paper: -5 mm).")
    u_max_mm: float = Field(20.0, description="Highest target length difference, mm (paper: 20 mm).")

    @model_validator(mode="after")
    def _ordered(self) -> "LimitsConfig":
        if not self.u_min_mm < self.u_max_mm:
            raise ValueError(f"u_min_mm ({self.u_min_mm}) must be below u_max_mm ({self.u_max_mm})")
        return self

    @property
    def u_min(self) -> float:
        """u_min in model units (mm/10)."""
        return float(units.length_mm_to_model(self.u_min_mm))

    @property
    def u_max(self) -> float:
        """u_max in model units (mm/10)."""
        return float(units.length_mm_to_model(self.u_max_mm))


class ModelConfig(_Section):
    """The predictive model f (paper §III-B)."""

    horizon_T: int = Field(10, ge=1, le=200, description="Steps predicted ahead, T (paper: 10 = 2 s at 5 Hz).")
    plan_features: tuple[str, ...] = Field(
        (),
        max_length=16,
        description="The arm's plan features a newly trained model takes per step (arm/plan's names, e.g. "
        "amplitude_m, offset_m): a motion-aware model f(s, i, u[t..t+T-1], plan[t..t+T-1]). Empty: the paper's model.",
    )
    hidden: tuple[int, ...] = Field(
        (100, 100, 100), min_length=1, description="Hidden units; with input and output, five layers (paper)."
    )
    normalise: bool = Field(
        True,
        description="(choice) Standardise inputs and outputs by the training data's mean/std; "
        "folded into the first and last layers, so the model still takes and returns model units.",
    )

    @model_validator(mode="after")
    def _positive_hidden(self) -> "ModelConfig":
        if any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden sizes must be positive, got {self.hidden}")
        return self


class SearchConfig(_Section):
    """Random search behaviour (paper §III-C)."""

    mode: Literal["variable", "constant"] = Field("variable", description="Variable Search or Constant Search.")
    c_rand_mm: float = Field(3.0, gt=0, description="C_rand: largest per-step random change of u, mm (paper: 3 mm).")
    c_time_per_step: float = Field(0.02, ge=0, description="C_time in du = C_rand*sin(C_time*t), 1/step (paper: 0.02).")
    steps: int = Field(900, ge=1, description="Search length in control steps (paper: 3 min at 5 Hz = 900).")
    seed: int = Field(0, description="Seed of the search's random generator.")
    task_u_min: float = Field(
        -0.5, description="Search during the task motion: lowest u, model units (-5 mm: u_min, the tightest)."
    )
    task_u_max: float = Field(
        0.5,
        description="Search during the task motion: highest u, model units (+5 mm, not the static 20 mm: a loose grip drops a moving tool).",
    )
    release_fraction: float = Field(
        0.3,
        gt=0,
        lt=1,
        description="Search during the task: the recording ends (a re-grasp follows) once the summed load cells fall below this share of their value at its start.",
    )
    release_window_steps: int = Field(
        5,
        ge=1,
        description="Search during the task: the load cells are averaged over this many steps (one hammer stroke at 5 Hz) before the release test.",
    )
    plan_bouts_s: tuple[float, float] = Field(
        (6.0, 4.0),
        description="Search for a motion-aware model (the 'plan' models): the "
        "task motion runs in bouts of this (work, rest), s, unless the tool has bouts of its own, so that "
        "the data holds onsets, pauses and the plan that announces them.",
    )
    task_episodes: int = Field(
        6,
        ge=0,
        description="Episodes of search during the task motion mixed into the adaptive model's data (each ends at a release or after the episode's steps).",
    )

    @property
    def c_rand(self) -> float:
        """C_rand in model units (mm/10)."""
        return float(units.length_mm_to_model(self.c_rand_mm))


#: A search during the task records until ``task_episodes * episode steps`` rows are in, in at
#: most this many times ``task_episodes`` recordings: a recording ends when the grip is lost, and
#: a tool that is lost easily would otherwise give a fraction of the task data (the broom: 15-58
#: of 180 rows a recording). Not a setting: changing it changes what a cached dataset means.
TASK_SEARCH_MAX_RECORDINGS = 3


class TrainConfig(_Section):
    """Training of f (paper §III-C)."""

    batch_size: int = Field(10, ge=2, description="C_batch^train (paper: 10). At least 2 for BatchNorm.")
    epochs: int = Field(300, ge=1, description="C_epoch^train (paper: 300).")
    lr: float = Field(1e-3, gt=0, description="(choice) Adam learning rate; the paper names no optimiser.")
    train_fraction: float = Field(0.8, gt=0, lt=1, description="Share of time blocks used for training (paper: 8:2).")
    split_block_steps: int = Field(
        50,
        ge=1,
        description="(choice) The split is by time blocks of this many steps, every fifth block (for 8:2) "
        "held out, so overlapping windows never leak test data into training.",
    )
    seed: int = Field(0, description="Seed for weight init and batch shuffling.")
    device: str = Field("auto", description="'auto' (CUDA when present), 'cpu' or 'cuda[:N]'.")
    torch_threads: int = Field(
        1,
        ge=0,
        description="CPU threads for training and fine-tunes; 0 keeps torch's default (all cores). 1 by default: batches of 10 rows gain nothing from more, and on a machine whose cores other processes use, OpenMP's spinning threads made training 20-60x slower (measured on 2 cores: 20 epochs in 42-126 s with 2 threads, 2.0-3.7 s with 1).",
    )
    # the grip forecast's classifier (shared/model/grip.py), from recordings that carry ground truth
    grip_label_slide_mm: float = Field(
        1.0,
        gt=0,
        description="A recorded window held if the tool slid by at most this over the horizon, mm (the holding rule's default).",
    )
    grip_label_turn_deg: float = Field(15.0, gt=0, description="... and turned by at most this, deg.")


class StabilizerConfig(_Section):
    """The grasping stabilizer optimiser (paper §III-D, §III-E)."""

    c_opt: int = Field(13, ge=0, description="C_opt: shifted, noised copies of the previous solution (paper: 13).")
    c_const: int = Field(13, ge=0, description="C_const: constant sequences from u_min to u_max (paper: 13).")
    c_min: float = Field(0.1, ge=0, description="C_min: weight of ||u||^2 in L_opt (paper: 0.1).")
    c_adj: float = Field(0.1, ge=0, description="C_adj: weight of the smoothness term in L_opt (paper: 0.1).")
    gamma_max: float = Field(0.5, ge=0, description="gamma_max of the line search (paper: 0.5).")
    c_batch: int = Field(13, ge=1, description="C_batch^opt: line-search candidates, gamma in [0, gamma_max] (paper: 13).")
    c_epoch: int = Field(10, ge=0, description="C_epoch^opt: gradient steps per control step (paper: 10).")
    c_loss: float = Field(10.0, ge=1, description="C_loss: weight where the prediction is below s_keep (paper: 10).")
    weight_per: Literal["element", "step"] = Field(
        "element",
        description="(choice) Where C_loss applies: each sensor element below s_keep (default), or a whole predicted step whose summed deviation is below (the paper writes w_i per time step).",
    )
    holding_weight: float = Field(
        0.0,
        ge=0,
        le=1000,
        description="(ours) Weight of the holding term in L_opt: the predicted net load-cell force across the handle and its "
        "moment, each step, against s_keep's (shared/contracts/holding.py; needs hand.loadcell_pos_mm). 0: none, the paper's L_opt.",
    )
    init_noise: float = Field(0.1, ge=0, description="Half-width of the uniform noise on shifted candidates (paper: 0.1).")
    fix_first_step: bool = Field(
        True,
        description="(choice) The first step of every candidate is the command already sent, and is "
        "never changed by the optimiser: u_opt[t] went out the step before (paper §III-E).",
    )
    dtype: Literal["float32", "float64"] = Field("float32", description="Arithmetic of the fast optimiser.")
    device: str = Field(
        "auto",
        min_length=1,
        description="'auto' (a CUDA GPU when torch sees one, else the numpy core), "
        "'numpy' (the fast single-thread CPU core), or a torch device ('cuda', 'cuda:1', 'cpu').",
    )

    cpu_kernel: Literal["auto", "fused", "numpy"] = Field(
        "auto",
        description="How the numpy core runs a step: 'fused' (the whole search compiled into one "
        "call, numba; hands served together share it), 'numpy' (one numpy call per array operation), or "
        "'auto' (fused when numba is installed and dtype is float32).",
    )
    stack_hands: bool = Field(
        True,
        description="Hands served together on one model go through the fused kernel's products "
        "together (fast; a hand's commands equal its commands alone to float32 rounding, "
        "docs/scaling.md). False: each hand's own products, bit-identical to the hand alone "
        "(for runs that compare a hand alone with the same hand in a batch).",
    )

    @model_validator(mode="after")
    def _some_candidates(self) -> "StabilizerConfig":
        if self.c_opt + self.c_const < 1:
            raise ValueError("c_opt + c_const must be at least 1: the optimiser needs a candidate")
        return self


class AdaptConfig(_Section):
    """Online adaptation (the paper's future work; the ``adaptive`` condition): while stabilizing,
    the optimizer keeps a rolling window of what the hand did and asks the trainer to fine-tune the
    model on it; the new version replaces the current one only if it predicts the most recent
    held-out steps better. Lockstep: the hand waits for each fine-tune (deterministic swaps at fixed
    steps; ``hand_io.lockstep_timeout_s`` must exceed a fine-tune's time). Real time: the fine-tune
    runs beside the control loop and the swap lands when it is ready."""

    every_steps: int = Field(50, ge=1, description="A fine-tune every this many stabilized steps (10 s at 5 Hz).")
    window_steps: int = Field(300, ge=20, description="The rolling window fine-tuned on, newest steps (60 s at 5 Hz).")
    holdout_steps: int = Field(
        40, ge=11, description="The newest steps of the window held out to validate a fine-tune (never trained on)."
    )
    min_steps: int = Field(100, ge=20, description="No fine-tune before the trial has this many steps.")
    epochs: int = Field(15, ge=1, description="Fine-tune epochs over the window's training part.")
    lr: float = Field(3e-4, gt=0, description="Adam learning rate of a fine-tune (below training's: a nudge, not a retrain).")
    margin: float = Field(
        0.02,
        ge=0,
        lt=1,
        description="A fine-tune is kept only if its held-out error is below (1 - margin) x the current model's.",
    )
    timeout_s: float = Field(60.0, gt=0, description="How long the optimizer waits for a fine-tune's reply.")


class ControlConfig(_Section):
    """Timing of the control loop."""

    rate_hz: float = Field(5.0, gt=0, le=1000, description="Control rate, Hz (paper: 5 Hz).")
    realtime_priority: int = Field(
        0,
        ge=0,
        le=98,
        description="SCHED_FIFO priority (1-98) of the control path: hand-IO, the optimizer and the router run every "
        "thread at it, ahead of all normal work on their computer (shared/runtime/realtime.py). 0: the OS's normal "
        "scheduling. Needs CAP_SYS_NICE or an rtprio limit; refused, a service says so and runs normally.",
    )

    sensor_rate_hz: float = Field(
        0.0,
        ge=0,
        le=1000,
        description="The sensors' rate, Hz: the hand reads (and hand_io's reflex acts) this often, a whole multiple of "
        "rate_hz; the search, the model's step, recording and training stay at rate_hz. 0: the control rate.",
    )

    @model_validator(mode="after")
    def _sensors_a_multiple(self) -> "ControlConfig":
        if self.sensor_rate_hz:
            k = self.sensor_rate_hz / self.rate_hz
            if k < 1 - 1e-9 or abs(k - round(k)) > 1e-6:
                raise ValueError(
                    f"control.sensor_rate_hz ({self.sensor_rate_hz:g}) must be a whole multiple of control.rate_hz ({self.rate_hz:g})"
                )
        return self

    @property
    def period_s(self) -> float:
        """Control period in seconds."""
        return 1.0 / self.rate_hz

    @property
    def sensor_hz(self) -> float:
        """The sensors' rate, Hz (the control rate unless ``sensor_rate_hz`` is set)."""
        return self.sensor_rate_hz or self.rate_hz

    @property
    def readings_per_step(self) -> int:
        """Driver readings per control step (1 unless the sensors are faster)."""
        return max(1, round(self.sensor_hz / self.rate_hz))


class BusConfig(_Section):
    """How a service joins the Zenoh bus. Defaults: peer on loopback, multicast scouting off."""

    mode: Literal["peer", "client", "router"] = Field("peer", description="Zenoh session mode.")
    listen: tuple[str, ...] = Field((), description="Endpoints to listen on, e.g. tcp/127.0.0.1:7447.")
    connect: tuple[str, ...] = Field((), description="Endpoints to connect to (a router, or other peers).")
    multicast_scouting: bool = Field(False, description="Zenoh multicast discovery; off so tests and demos stay on loopback.")
    hand_id: str = Field(
        "hand0", min_length=1, pattern=r"^[A-Za-z0-9_-]+$", description="Which hand: keys live under grasp/<hand_id>/."
    )
    connect_timeout_ms: int = Field(5000, ge=0, description="How long a client waits for its router at open.")
    express: bool = Field(
        True,
        description="Send every message in a transport frame of its own at once (Zenoh's express). Off: messages put "
        "back to back share a frame (an optimizer answering a batch of hands in one tick): a sixth of the CPU a "
        "message in a burst, measured; in the loop, no gain and ~0.1 ms more latency (docs/scaling.md).",
    )
    lease_s: float = Field(
        LEASE_S,
        ge=1.0,
        le=60.0,
        description="Zenoh's lease on this session's links, s (transport/link/tx/lease; keep-alives go 4 times a lease): "
        "the other end ends a link it has not heard from for this long. Zenoh's default is 10 s; after a cut that only "
        "one end saw, the other holds the old link for a lease and refuses the reconnection until then "
        "(tests/integration/test_stale_link.py).",
    )
    open_retry_s: float = Field(
        30.0,
        ge=0,
        description="A router that cannot be reached at start is retried with backoff for this long, s (0: fail at once).",
    )
    zenoh_config: str = Field(
        "", description="A Zenoh JSON5 config file applied first (TLS, anything not set here); the fields above override it."
    )
    tls_root_ca: str = Field(
        "", description="CA certificate that signed the router's (tls/ endpoints); empty: the zenoh config file's."
    )
    user: str = Field("", description="Zenoh user/password authentication: the user name (empty: none).")
    password_env: str = Field(
        "GRASP_ZENOH_PASSWORD",
        pattern=r"^[A-Z_][A-Z0-9_]*$",
        description="Environment variable holding the password (never the config file).",
    )
    probe_period_s: float = Field(
        10.0,
        gt=0,
        description="Client mode: a compute service asks one of its own queryables through the router this often, s (shared.service.BusProbe).",
    )
    probe_dead_s: float = Field(
        60.0,
        ge=0,
        description="Client mode: no answer through the router for this long and the service exits for its supervisor to restart it, s (0: no probe).",
    )

    @model_validator(mode="after")
    def _probe_sees_two_misses(self) -> "BusConfig":
        if 0 < self.probe_dead_s < 2 * self.probe_period_s:
            raise ValueError(
                "bus.probe_dead_s must be 0 (no probe) or at least twice bus.probe_period_s: one missed probe is not a stale link"
            )
        return self

    @property
    def prefix(self) -> str:
        """The key prefix of this hand."""
        return f"grasp/{self.hand_id}/"


class ReflexConfig(_Section):
    """hand_io's reflex: a bounded rule, not a controller (docs/design.md, "The clocks, the sensors'
    rate and where the reflex runs"). A command that carries a reference (``Command.reflex_ref_n``: the load-cell force the
    model expects) arms it; at every reading until the next command, a shortfall below the
    reference squeezes every channel by ``gain x shortfall``, the squeeze letting go at
    ``decay_per_s``, within these limits. Off in hold; under the watchdog it takes no new squeeze
    and lets go of the one there."""

    enabled: bool = Field(
        True, description="Whether hand_io runs a reflex a command asks for (false: commands' references are ignored)."
    )
    max_mm: float = Field(
        3.0, ge=0, le=20, description="The most extra squeeze, mm (on top of the command, inside [u_min, u_max])."
    )
    max_step_mm: float = Field(
        1.5, gt=0, le=20, description="The most the reflex squeeze may grow from one reading to the next, mm: its own rate limit."
    )
    max_gain_mm_per_n: float = Field(
        0.5, ge=0, le=10, description="The largest gain a command may ask for, mm per N of shortfall."
    )
    deadband_n: float = Field(
        0.0, ge=0, description="A shortfall up to this is no shortfall, N (the load cells' noise and the ripple within a period)."
    )
    decay_per_s: float = Field(
        0.59,
        gt=0,
        lt=1,
        description="The share of the squeeze still there a second later once the shortfall has gone (0.9 per 200 ms).",
    )


class HandIOConfig(_Section):
    """The safety gate at the hand."""

    reflex: ReflexConfig = Field(
        default_factory=ReflexConfig, description="hand_io's reflex at the sensors' rate (bounded rule)."
    )

    max_du_per_step: float = Field(
        0.5, gt=0, description="Rate limit: largest change of u per control step, model units (0.5 = 5 mm)."
    )
    watchdog_periods: int = Field(
        3, ge=1, description="Periods without a valid command before the watchdog holds the last safe command."
    )
    lockstep_timeout_s: float = Field(
        10.0,
        gt=0,
        description="Lockstep: how long to wait for the active controller's command before counting a miss (an online fine-tune, ~1 s, runs within it).",
    )
    connect_timeout_s: float = Field(
        30.0, gt=0, description="How long to wait at start for the driver's liveliness token (alive/driver)."
    )
    driver_timeout_periods: int = Field(
        10,
        ge=2,
        description="Periods without any reading before the driver counts as gone (an event, driver_present=false; hand-IO holds and waits for it). Lockstep: at least 2.5 s, since an idle simulator repeats its reading every 0.5 s.",
    )


class ListeningConfig(_Section):
    """The simulated arm that listens to the grip forecast (a tool with ``arm_listens``;
    services/sim_hand/arm.py): once per stroke it takes in the latest forecast."""

    min_scale: float = Field(0.5, gt=0, le=1, description="The smallest stroke scale it slows to (x the stroke's amplitude).")
    down_factor: float = Field(
        0.8, gt=0, lt=1, description="A forecast that the grip will not hold multiplies the next stroke's scale by this."
    )
    up_step: float = Field(0.05, ge=0, le=1, description="A forecast that it holds adds this to the scale (to at most 1).")
    wait_ms: float = Field(
        200.0,
        ge=0,
        le=5000,
        description="Lockstep: how long the arm waits, where it draws a stroke, for the forecast of the step before "
        "(so that a trial's course depends on its seed alone); without one it keeps its scale.",
    )


class SimHandConfig(_Section):
    """The simulated hand service."""

    task: str = Field(
        "hammer",
        min_length=1,
        description="The tool-use task: a task registered in the simulator (hammer, vacuum, broom, plug-ins).",
    )
    hand: str = Field(
        "flexible",
        min_length=1,
        description="Which simulated hand: a hand registered in the simulator (flexible: the project's; myohand: MyoSuite's "
        "MyoHand; plug-ins). `--hand NAME` also applies the hand's preset (its sizes); docs/hands.md.",
    )
    seed: int = Field(0, description="Seed of the simulation's noise and jitter.")
    clock: Literal["lockstep", "realtime"] = Field("lockstep", description="Lockstep (deterministic) or real time.")
    plan_steps: int = Field(
        20,
        ge=0,
        le=200,
        description="Rows of the arm's plan published on arm/plan with every reading "
        "(control periods ahead; at least model.horizon_T for a motion-aware model; 0: no plan).",
    )
    record_load: bool = Field(
        True,
        description="Record the tool's load on the hand and the summed tension every 5th physics step (12.5 ms) "
        "(ground truth on sim/truth, for the tension-load coupling; ~10 % of a physics step's time).",
    )
    listening: ListeningConfig = Field(
        default_factory=ListeningConfig, description="The arm that listens to the grip forecast (a tool's arm_listens)."
    )
    clock_phase: float = Field(
        0.0,
        ge=0.0,
        lt=1.0,
        description="Real time: where in the control period this hand's ticks fall, "
        "as a fraction of the period on the machine's monotonic clock. Several simulated hands on one "
        "machine tick at staggered phases (up --hands sets k/N) so their physics never all runs at once; "
        "the simulation itself is unchanged.",
    )


class MonitorConfig(BaseModel):
    """Where monitoring goes. Off unless a sink is chosen."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sink: Literal["none", "file", "grpc", "serve"] = Field(
        "none", description="none, a .rrd file, a viewer (grpc), or serve for a viewer to connect."
    )
    path: str = Field("", description="For file: the recording's path; each service writes <path>.<service>.rrd beside it.")
    url: str = Field("", description="Viewer URL (rerun+http://HOST:9876/proxy); with sink=file, logged to both.")
    recording_id: str = Field("", description="One id for every process of a run; empty: a fresh one per process.")
    queue_size: int = Field(4096, ge=16, description="Bounded queue of pending log calls; beyond it data is dropped and counted.")
    serve_port: int = Field(9876, ge=1, le=65535, description="Port for sink=serve.")


class OptimizerServiceConfig(_Section):
    """The optimizer service's wiring: which hands one optimizer serves."""

    hands: tuple[str, ...] = Field(
        (),
        description="The hands this optimizer serves, by hand_id (each its own keys under "
        "grasp/<hand_id>/, controller, seed, s_keep and stats); empty: bus.hand_id alone. Models "
        "come from each hand's own trainer, else from the trainer of bus.hand_id.",
    )
    plan_wait_ms: float = Field(
        200.0,
        ge=0,
        le=5000,
        description="Lockstep: how long a controller that takes the arm's plan "
        "waits for the plan of its state's step (it goes out ahead of the reading, on another path); "
        "real time never waits: a late plan is a missing one.",
    )
    gather_ms: float = Field(
        0.0,
        ge=0,
        le=1000,
        description="Serving several hands: after a hand's state arrives, wait up to this long for the others' before "
        "stepping (every hand's fresh state in one batched search, which costs a hand a third of its search alone); "
        "0: step at once. Each command is up to this much later; keep it well inside the control period. Only hands "
        "heard from within the last two control periods are waited for.",
    )
    stats_every_steps: int = Field(
        1,
        ge=1,
        le=100_000,
        description="Publish a hand's step figures (optimizer/stats: latency, opt_ms, L_opt, the model's prediction "
        "error) every this many steps, staggered across the hands served; 1: every step, which a trial's recorder (the "
        "lab's experiments) needs: it waits up to 5 s for a step's figures. A box serving many hands sets it higher: "
        "the message and the prediction error cost a hand-step about a third of what the rest of its messaging does "
        "(docs/scaling.md). With the monitor on, the prediction error is still computed every step.",
    )
    forecast: bool = Field(
        True,
        description="Publish the grip forecast (grip/forecast) every step of a model-based controller, "
        "where the hand declares its load-cell layout (hand.loadcell_pos_mm); it costs one more forward pass.",
    )
    forecast_warn_p: float = Field(
        0.5,
        gt=0,
        lt=1,
        description="The forecast warns (holds false) where its model's classifier puts the chance that the grip will not "
        "hold over the horizon (p_slip) at this or above (shared/model/grip.py).",
    )

    @field_validator("hands")
    @classmethod
    def _valid_ids(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        import re

        bad = [h for h in v if not re.fullmatch(r"[A-Za-z0-9_-]+", h)]
        if bad:
            raise ValueError(f"hand ids may hold letters, digits, '_' and '-' only: {bad}")
        if len(set(v)) != len(v):
            raise ValueError(f"a hand is listed twice: {sorted(h for h in set(v) if v.count(h) > 1)}")
        return v


class Config(_Section):
    """The whole configuration; every default is the paper's value."""

    hand: HandDims = Field(default_factory=HandDims, description="Signal sizes.")
    limits: LimitsConfig = Field(default_factory=LimitsConfig, description="Range of u.")
    model: ModelConfig = Field(default_factory=ModelConfig, description="The predictive model f.")
    search: SearchConfig = Field(default_factory=SearchConfig, description="Random search.")
    train: TrainConfig = Field(default_factory=TrainConfig, description="Training.")
    stabilizer: StabilizerConfig = Field(default_factory=StabilizerConfig, description="The optimiser.")
    control: ControlConfig = Field(default_factory=ControlConfig, description="Control loop timing.")
    adapt: AdaptConfig = Field(
        default_factory=AdaptConfig,
        description="Online adaptation: the optimizer's fine-tune loop and the trainer's fine-tunes, for a controller that adapts (adaptive).",
    )
    controllers: dict[str, dict[str, Any]] = Field(
        default_factory=dict,
        description="Each controller's own settings, a section per controller (controllers.firm.squeeze_mm ...): "
        "its file declares them, `grasp-stabilizer config` prints them with their defaults.",
    )
    hands: dict[str, dict[str, Any]] = Field(
        default_factory=dict,
        description="Each simulated hand's own settings, a section per hand (hands.myohand.channels ...): its file "
        "declares them (services/sim_hand/hands/).",
    )
    bus: BusConfig = Field(default_factory=BusConfig, description="The Zenoh bus.")
    hand_io: HandIOConfig = Field(default_factory=HandIOConfig, description="The safety gate at the hand.")
    sim_hand: SimHandConfig = Field(default_factory=SimHandConfig, description="The simulated hand service.")
    optimizer: OptimizerServiceConfig = Field(
        default_factory=OptimizerServiceConfig, description="The optimizer service: the hands it serves."
    )
    data_dir: str = Field("runs/data", description="Where datasets and models are stored.")
    plugins: list[str] = Field(
        default_factory=list,
        description="Python modules imported by every process at start: each registers controllers or tasks (docs/extending.md).",
    )
    monitor: MonitorConfig = Field(default_factory=MonitorConfig, description="Live monitoring in Rerun.")

    @model_validator(mode="after")
    def _blocks_hold_a_window(self) -> "Config":
        if self.train.split_block_steps <= self.model.horizon_T:
            raise ValueError(
                f"train.split_block_steps ({self.train.split_block_steps}) must exceed model.horizon_T "
                f"({self.model.horizon_T}): a window spans T+1 steps of one block"
            )
        if self.stabilizer.holding_weight > 0 and self.hand.loadcell_pos_mm is None:
            raise ValueError(
                "stabilizer.holding_weight > 0 needs the load cells' layout, hand.loadcell_pos_mm (a simulated hand's preset gives it)"
            )
        return self

    @property
    def model_input_dim(self) -> int:
        """13 + 8 + 4*T = 61 with the paper's dims."""
        return (
            self.hand.contact_dim
            + self.hand.control_dim
            + (len(self.model.plan_features) + self.hand.n_muscles) * self.model.horizon_T
        )

    @property
    def model_output_dim(self) -> int:
        """13*T = 130 with the paper's dims."""
        return self.hand.contact_dim * self.model.horizon_T


def _format_validation_error(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        parts.append(f"{loc}: {e['msg']}")
    return "invalid configuration: " + "; ".join(parts)


def build_config(data: Mapping[str, Any] | None = None, overrides: Sequence[str] | Mapping[str, Any] = ()) -> Config:
    """Validate a config from a mapping plus overrides (``"stabilizer.c_epoch=5"`` or a dict).

    Raises :class:`ConfigError` naming every offending field.
    """
    tree = config_tree(data, overrides)
    try:
        cfg = Config.model_validate(tree)
    except ValidationError as err:
        raise ConfigError(_format_validation_error(err)) from None
    if cfg.plugins:  # every process builds its config first: so every process knows the plug-ins' names
        from grasp_stabilizer.shared.contracts.controllers import load_plugins

        try:
            load_plugins(cfg.plugins)
        except ImportError as err:
            raise ConfigError(f"invalid configuration: {err}") from None
    if cfg.controllers:
        # the section names only: their values are checked against each controller's settings
        # model where it is built (the optimizer), so light processes import no controller
        from grasp_stabilizer.shared.contracts.controllers import check_sections

        check_sections(cfg)
    return cfg


def with_overrides(cfg: Config, overrides: Sequence[str] | Mapping[str, Any] = ()) -> Config:
    """``cfg`` with ``overrides`` applied (dotted keys), validated again."""
    return build_config(cfg.model_dump(mode="json"), overrides)


def save_config(cfg: Config, path: str | Path) -> Path:
    """Write the resolved config as one JSON file (what every launched process reads)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(cfg.model_dump_json(indent=1) + "\n")
    return p


def load_config(path: str | Path | None = None, overrides: Sequence[str] | Mapping[str, Any] = ()) -> Config:
    """Load a JSON config file (optional) and apply overrides; defaults are the paper's."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {p}") from None
        except json.JSONDecodeError as err:
            raise ConfigError(f"config file {p} is not valid JSON: {err}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {p} must hold a JSON object")
    return build_config(data, overrides)
