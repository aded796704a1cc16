"""Training of the predictive model f (paper §III-C): the pure core, no zenoh.

Windows ``(s_t, i_t, u[t..t+T-1]) -> s[t+1..t+T]`` are cut from recorded episodes. (choice) The
train/test split is by time block: the time axis of every episode is cut into blocks of
``split_block_steps``, and of every 1/(1-train_fraction) consecutive blocks the last is held out
(8:2 with the defaults); blocks run on across consecutive episodes. A window is kept only if all the steps it touches lie in one split, so
overlapping windows never leak test data into training. Loss is ``L_origin`` (MSE), optimiser Adam
(choice; the paper names none), batch 10, 300 epochs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterator, Sequence

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.contracts import units
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.holding import HoldingLayout, holding_band
from grasp_stabilizer.shared.model import grip
from grasp_stabilizer.shared.model.dataset import Episode
from grasp_stabilizer.shared.model.devices import torch_device
from grasp_stabilizer.shared.model.grip import GripClassifier


class TrainingDataError(ValueError):
    """The data cannot train a model (too short for one window, wrong dims)."""


@dataclass(frozen=True)
class Windows:
    """Model inputs ``x (n, 61)`` and targets ``y (n, 130)``, split into train and test."""

    x_train: NDArray[np.float64]
    y_train: NDArray[np.float64]
    x_test: NDArray[np.float64]
    y_test: NDArray[np.float64]
    # s_t repeated T times for the test windows: the "no change" prediction, a baseline
    y_test_hold: NDArray[np.float64]


def split_labels(n_steps: int, block: int, train_fraction: float) -> NDArray[np.bool_]:
    """True for the steps of an episode that belong to training."""
    period = max(2, round(1.0 / (1.0 - train_fraction)))
    blocks = np.arange(n_steps) // block
    return (blocks % period) != period - 1


def _window_counts(n_steps: int, cfg: Config) -> tuple[int, int]:
    """(training, test) windows that one episode of ``n_steps`` gives."""
    T = cfg.model.horizon_T
    n = n_steps - T
    if n <= 0:
        return 0, 0
    label = split_labels(n_steps, cfg.train.split_block_steps, cfg.train.train_fraction)
    lab = label[np.arange(n)[:, None] + np.arange(T + 1)[None, :]]
    return int(lab.all(axis=1).sum()), int((~lab).all(axis=1).sum())


def steps_needed(cfg: Config) -> int:
    """The fewest steps one recorded episode needs to train (enough training windows for a batch,
    and one test window, under the configured split); found by bisection, the counts only grow."""

    def enough(n: int) -> bool:
        tr, te = _window_counts(n, cfg)
        return tr >= cfg.train.batch_size and te >= 1

    lo, hi = cfg.model.horizon_T, cfg.model.horizon_T + 1
    while not enough(hi):
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if enough(mid) else (mid, hi)
    return hi


def episode_windows(
    episodes: Sequence[Episode], cfg: Config
) -> Iterator[tuple[int, NDArray[np.int64], bool, NDArray[np.float64], NDArray[np.float64]]]:
    """Every window of ``episodes`` under the split (see the module doc): per episode and split,
    ``(episode index, window starts, in training, x, y)``."""
    T = cfg.model.horizon_T
    dims = (cfg.hand.contact_dim, cfg.hand.control_dim, cfg.hand.n_muscles)
    n_plan = len(cfg.model.plan_features)
    offset = 0  # blocks run on across episodes, so short episodes still feed the test split
    for k, ep in enumerate(episodes):
        got = (ep.s.shape[1], ep.i.shape[1], ep.u.shape[1])
        if got != dims:
            raise TrainingDataError(f"episode {k} has dims (s, i, u) = {got}, config wants {dims}")
        n = len(ep) - T  # window starts t = 0..n-1 need steps t..t+T
        label = split_labels(offset + len(ep), cfg.train.split_block_steps, cfg.train.train_fraction)[offset:]
        offset += len(ep)
        if n <= 0:
            continue
        starts = np.arange(n)
        # a window touches steps t..t+T; keep it only if they all share one label
        idx = starts[:, None] + np.arange(T + 1)[None, :]
        lab = label[idx]
        pure = lab.all(axis=1) | (~lab).all(axis=1)
        for is_train in (True, False):
            sel = starts[pure & (lab[:, 0] == is_train)]
            if len(sel) == 0:
                continue
            u_win = ep.u[sel[:, None] + np.arange(T)[None, :]].reshape(len(sel), -1)
            parts = [ep.s[sel], ep.i[sel]]
            if n_plan:  # the motion-aware model: the arm's plan over the window, before u
                plan = ep.plan if ep.plan is not None else np.zeros((len(ep), n_plan))  # no record: no motion
                if plan.shape[1] != n_plan:
                    raise TrainingDataError(f"episode {k} has {plan.shape[1]} plan features, model.plan_features names {n_plan}")
                parts.append(plan[sel[:, None] + np.arange(T)[None, :]].reshape(len(sel), -1))
            x = np.concatenate([*parts, u_win], axis=1)
            y = ep.s[sel[:, None] + np.arange(1, T + 1)[None, :]].reshape(len(sel), -1)
            yield k, sel, is_train, x, y


def make_windows(episodes: Sequence[Episode], cfg: Config) -> Windows:
    """Cut training and test windows from ``episodes`` (see the module doc for the split)."""
    T = cfg.model.horizon_T
    xs: dict[bool, list[NDArray[np.float64]]] = {True: [], False: []}
    ys: dict[bool, list[NDArray[np.float64]]] = {True: [], False: []}
    hold: list[NDArray[np.float64]] = []
    for k, sel, is_train, x, y in episode_windows(episodes, cfg):
        xs[is_train].append(x)
        ys[is_train].append(y)
        if not is_train:
            hold.append(np.tile(episodes[k].s[sel], (1, T)))
    n_tr = sum(len(a) for a in xs[True])
    n_te = sum(len(a) for a in xs[False])
    if n_tr < cfg.train.batch_size or n_te < 1:
        total = sum(len(e) for e in episodes)
        raise TrainingDataError(
            f"data too short: {total} steps give {n_tr} training and {n_te} test windows of T={T}; "
            f"need at least {cfg.train.batch_size} training windows and one test window: record at least "
            f"{steps_needed(cfg)} steps in one episode (collect --steps {steps_needed(cfg)})"
        )
    cat = lambda parts, w: np.concatenate(parts, axis=0) if parts else np.empty((0, w))  # noqa: E731
    return Windows(
        x_train=cat(xs[True], cfg.model_input_dim),
        y_train=cat(ys[True], cfg.model_output_dim),
        x_test=cat(xs[False], cfg.model_input_dim),
        y_test=cat(ys[False], cfg.model_output_dim),
        y_test_hold=cat(hold, cfg.model_output_dim),
    )


@dataclass
class TrainResult:
    """A trained model and the curves a user plots."""

    model: "object"  # grasp_stabilizer.shared.model.torch_model.PredictiveModel (typed loosely: torch is imported lazily)
    train_loss: list[float]  # L_origin per epoch, model units^2
    test_loss: list[float]
    hold_test_loss: float  # L_origin of predicting "no change" on the test windows
    n_train: int
    n_test: int
    seconds: float
    device: str
    extra: dict[str, float] = field(default_factory=dict)
    #: the grip forecast's calibration from these recordings (holding.holding_band); None: no layout
    holding_band: list[tuple[float, float]] | None = None
    #: ... and its classifier, from their ground truth (shared/model/grip.py); None: none recorded
    grip_classifier: GripClassifier | None = None


def resolve_device(name: str) -> str:
    """The torch device training runs on (``train.device``; ``auto`` as everywhere: CUDA if there, else CPU)."""
    return torch_device(name)


ProgressFn = Callable[[int, int, float, float], None]


def train_epoch(
    model: "object",
    x: "object",
    y_n: "object",
    opt: "object",
    batch_size: int,
    n_batches: int,
    gen: "object",
    freeze_bn: bool = False,
) -> None:
    """One epoch of minibatch Adam on standardised targets ``y_n``, shuffled by ``gen`` (training
    and fine-tunes alike); ``freeze_bn`` keeps BatchNorm on its running statistics."""
    import torch

    model.train()  # type: ignore[attr-defined]
    if freeze_bn:
        for bn in model.norms:  # type: ignore[attr-defined]
            bn.eval()
    perm = torch.randperm(len(x), generator=gen).to(x.device)  # type: ignore[arg-type, attr-defined]
    for k in range(n_batches):
        idx = perm[k * batch_size : (k + 1) * batch_size]
        loss = torch.nn.functional.mse_loss(model.forward_normalised(x[idx]), y_n[idx])  # type: ignore[attr-defined, index]
        opt.zero_grad(set_to_none=True)  # type: ignore[attr-defined]
        loss.backward()
        opt.step()  # type: ignore[attr-defined]


def train_model(episodes: Sequence[Episode], cfg: Config, progress: ProgressFn | None = None) -> TrainResult:
    """Train f on ``episodes``; ``progress(epoch, epochs, train_loss, test_loss)`` after each epoch."""
    import torch

    from grasp_stabilizer.shared.model.torch_model import PredictiveModel

    t_start = time.perf_counter()
    win = make_windows(episodes, cfg)
    tc = cfg.train
    device = resolve_device(tc.device)
    if tc.torch_threads:
        torch.set_num_threads(tc.torch_threads)
    gen = torch.Generator().manual_seed(tc.seed)
    torch.manual_seed(tc.seed)

    x_tr = torch.as_tensor(win.x_train, dtype=torch.float32, device=device)
    y_tr = torch.as_tensor(win.y_train, dtype=torch.float32, device=device)
    x_te = torch.as_tensor(win.x_test, dtype=torch.float32, device=device)
    y_te = torch.as_tensor(win.y_test, dtype=torch.float32, device=device)

    model = PredictiveModel.from_config(cfg).to(device)
    if cfg.model.normalise:
        model.set_normalisation(x_tr, y_tr)
    # Train in standardised output space (well-conditioned); report L_origin in model units.
    y_tr_n = (y_tr - model.out_mean) / model.out_std
    opt = torch.optim.Adam(model.parameters(), lr=tc.lr)
    n = len(x_tr)
    bs = tc.batch_size
    # BatchNorm cannot train on a batch of one: a last batch of one sample is dropped.
    n_batches = n // bs + (1 if n % bs >= 2 else 0)
    train_curve: list[float] = []
    test_curve: list[float] = []
    for epoch in range(tc.epochs):
        train_epoch(model, x_tr, y_tr_n, opt, bs, n_batches, gen)
        model.eval()
        with torch.no_grad():
            tr = float(torch.nn.functional.mse_loss(model(x_tr), y_tr))
            te = float(torch.nn.functional.mse_loss(model(x_te), y_te))
        train_curve.append(tr)
        test_curve.append(te)
        if progress is not None:
            progress(epoch + 1, tc.epochs, tr, te)
    model = model.cpu().eval()
    hold = float(np.mean((win.y_test_hold - win.y_test) ** 2))
    return TrainResult(
        model=model,
        train_loss=train_curve,
        test_loss=test_curve,
        hold_test_loss=hold,
        n_train=n,
        n_test=len(x_te),
        seconds=time.perf_counter() - t_start,
        device=device,
        extra={"batches_per_epoch": float(n_batches)},
        holding_band=recorded_holding_band(episodes, cfg),
        grip_classifier=fit_grip_classifier(model, episodes, cfg),
    )


def recorded_holding_band(episodes: Sequence[Episode], cfg: Config) -> list[tuple[float, float]] | None:
    """The range the holding quantities moved in ``episodes`` (the grip forecast's calibration:
    shared/contracts/holding.py), None where the hand declares no load-cell layout."""
    layout = HoldingLayout.from_config(cfg.hand)
    if layout is None:
        return None
    n_m = cfg.hand.n_muscles
    return holding_band(layout, [units.loadcell_model_to_n(e.s[:, n_m:]) for e in episodes])


def fit_grip_classifier(model: "object", episodes: Sequence[Episode], cfg: Config) -> GripClassifier | None:
    """The grip forecast's classifier (shared/model/grip.py), from the windows of ``episodes`` that
    carry ground truth (of those recorded during the task, where there are any): the features from
    ``model``'s own predictions, fitted on the training split and scored on the test split (the
    model's split). None without a load-cell layout, or with too few labelled windows of either kind."""
    import torch

    layout = HoldingLayout.from_config(cfg.hand)
    if layout is None or not any(e.truth is not None for e in episodes):
        return None
    # the tool's own task data where there is some: the static search's windows hold a tool at rest
    during = {k for k, e in enumerate(episodes) if e.meta.get("during_task") and e.truth is not None}
    T, n_m = cfg.model.horizon_T, cfg.hand.n_muscles
    tc = cfg.train
    quantities = lambda s_rows: layout.of_states(s_rows, n_m)  # noqa: E731
    X: dict[bool, list[NDArray[np.float64]]] = {True: [], False: []}
    y: dict[bool, list[NDArray[np.float64]]] = {True: [], False: []}
    for k, sel, is_train, x, _ in episode_windows(episodes, cfg):
        ep = episodes[k]
        if ep.truth is None or (during and k not in during):
            continue
        held = grip.held_labels(ep.truth, T, tc.grip_label_slide_mm, tc.grip_label_turn_deg)[sel]
        known = np.isfinite(held)
        if not known.any():
            continue
        with torch.no_grad():
            pred = model(torch.as_tensor(x[known], dtype=torch.float32)).double().numpy()  # type: ignore[operator]
        q_pred = quantities(pred.reshape(len(pred), T, -1))
        q_all = quantities(ep.s)
        q_ref = q_all[0]  # the recording's grasp
        past = grip.past_change(q_all, T)[sel[known]]
        X[is_train].append(grip.features(q_pred, q_all[sel[known]], q_ref, past))
        y[is_train].append(held[known])
    cat = lambda parts: np.concatenate(parts) if parts else np.zeros((0, len(grip.FEATURES)))  # noqa: E731
    return grip.fit_classifier(
        cat(X[True]),
        np.concatenate(y[True]) if y[True] else np.zeros(0),
        cat(X[False]),
        np.concatenate(y[False]) if y[False] else np.zeros(0),
        T,
        tc.grip_label_slide_mm,
        tc.grip_label_turn_deg,
    )


# --- online adaptation: fine-tune on what the hand did, keep it only if it predicts better ---------
@dataclass
class FinetuneResult:
    """One fine-tune of the current model on a rolling window of the task's own steps.

    ``base_error`` / ``new_error``: ``L_origin`` (MSE, model units^2) of the current and the
    fine-tuned model on the held-out windows - the newest steps, never trained on. ``accepted``:
    the fine-tuned model predicts them better by the configured margin (only then is it kept)."""

    model: "object"
    base_error: float
    new_error: float
    accepted: bool
    n_train: int
    n_holdout: int
    seconds: float


def split_recent(episode: Episode, T: int, holdout_steps: int) -> tuple[Windows, int]:
    """Windows of one rolling window: training windows lie wholly in the older steps, held-out
    windows wholly in the newest ``holdout_steps`` (so validation never sees a trained-on step)."""
    n = len(episode)
    cut = n - holdout_steps
    if cut < T + 2 or holdout_steps < T + 1:
        raise TrainingDataError(
            f"a window of {n} steps with {holdout_steps} held out leaves no training or held-out window of T={T}"
        )

    def cut_windows(lo: int, hi: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        starts = np.arange(lo, hi - T)  # windows touch t..t+T, all inside [lo, hi)
        u_win = episode.u[starts[:, None] + np.arange(T)[None, :]].reshape(len(starts), -1)
        x = np.concatenate([episode.s[starts], episode.i[starts], u_win], axis=1)
        y = episode.s[starts[:, None] + np.arange(1, T + 1)[None, :]].reshape(len(starts), -1)
        return x, y

    x_tr, y_tr = cut_windows(0, cut)
    x_te, y_te = cut_windows(cut, n)
    hold = np.tile(episode.s[np.arange(cut, n - T)], (1, T))
    return Windows(x_tr, y_tr, x_te, y_te, hold), cut


def finetune(
    base: "object",
    episode: Episode,
    cfg: Config,
    seed: int = 0,
    holdout_steps: int | None = None,
    epochs: int | None = None,
    lr: float | None = None,
    margin: float | None = None,
) -> FinetuneResult:
    """Fine-tune a copy of ``base`` (a :class:`~grasp_stabilizer.shared.model.torch_model.PredictiveModel`)
    on ``episode`` (one rolling window, oldest step first) and validate it against ``base`` on the
    newest ``holdout_steps``. Defaults from ``cfg.adapt``.

    (choices) The normalisation and BatchNorm statistics of ``base`` are kept (frozen): a window of
    a few hundred steps is too little to re-estimate them, and the optimizer's folded network stays
    comparable. The loss is training's (MSE in standardised output space); errors are reported in
    model units. Deterministic for a given seed on one device."""
    import copy

    import torch

    ac = cfg.adapt
    holdout_steps = ac.holdout_steps if holdout_steps is None else holdout_steps
    epochs = ac.epochs if epochs is None else epochs
    lr = ac.lr if lr is None else lr
    margin = ac.margin if margin is None else margin
    t0 = time.perf_counter()
    if cfg.train.torch_threads:
        torch.set_num_threads(cfg.train.torch_threads)
    T = cfg.model.horizon_T
    win, _ = split_recent(episode, T, holdout_steps)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = copy.deepcopy(base).cpu()
    f32 = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    x_tr, y_tr, x_te, y_te = f32(win.x_train), f32(win.y_train), f32(win.x_test), f32(win.y_test)
    with torch.no_grad():
        base.eval()  # type: ignore[attr-defined]
        base_err = float(torch.nn.functional.mse_loss(base(x_te), y_te))  # type: ignore[operator]
    y_tr_n = (y_tr - model.out_mean) / model.out_std
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    bs = cfg.train.batch_size
    n = len(x_tr)
    for _ in range(epochs):
        # frozen BatchNorm statistics (see above): a last batch of one is fine here
        train_epoch(model, x_tr, y_tr_n, opt, bs, -(-n // bs), gen, freeze_bn=True)
    model.eval()
    with torch.no_grad():
        new_err = float(torch.nn.functional.mse_loss(model(x_te), y_te))
    accepted = bool(np.isfinite(new_err) and new_err < (1.0 - margin) * base_err)
    return FinetuneResult(model, base_err, new_err, accepted, n, len(x_te), time.perf_counter() - t0)
