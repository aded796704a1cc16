"""The predictive model f as a file: header, validated loading, and the folded inference network.

An artifact is one safetensors file. Its metadata holds a JSON header (:class:`ModelHeader`:
dims, T, units, normalisation, training data id, version); its tensors are the torch module's
parameters and BatchNorm statistics under fixed names. Never pickle.

This module needs no torch: the optimiser loads weights with ``safetensors.numpy`` and runs
:class:`FoldedNetwork`, in which BatchNorm and the input/output normalisation are folded into the
linear layers and ``sigmoid(x) = 0.5*tanh(x/2) + 0.5`` is folded too, so that inference is
``t_k = tanh(t_{k-1} @ A_k + c_k)`` with a final affine layer. Torch training lives in
:mod:`grasp_stabilizer.shared.model.torch_model`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.grip import GripClassifier
from grasp_stabilizer.shared.contracts.units import MODEL_UNITS

#: Key under which the JSON header is stored in the safetensors metadata.
HEADER_KEY = "grasp_stabilizer.header"
#: Version of the artifact layout; bumped on any incompatible change.
FORMAT_VERSION = 1


class ModelFormatError(ValueError):
    """A model file is unreadable, malformed, or does not fit the configured hand."""


class ModelHeader(BaseModel):
    """What a model artifact declares about itself; checked against the config on load."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    format_version: int = Field(FORMAT_VERSION, description="Artifact layout version.")
    contact_dim: int = Field(..., ge=1, description="Size of s = (F, C).")
    control_dim: int = Field(..., ge=1, description="Size of i = (l, l_dot).")
    n_muscles: int = Field(..., ge=1, description="Size of u per step.")
    horizon_T: int = Field(..., ge=1, description="Prediction horizon T in control steps.")
    plan_dim: int = Field(
        0, ge=0, le=16, description="Features per step of the arm's plan the model takes (0: the paper's model, no plan)."
    )
    plan_features: tuple[str, ...] = Field((), description="Their names, with units (arm/plan's features), in order.")
    hidden: tuple[int, ...] = Field(..., min_length=1, description="Hidden layer widths.")
    bn_eps: float = Field(1e-5, gt=0, description="BatchNorm epsilon used in training.")
    normalised: bool = Field(..., description="Whether norm.* tensors standardise inputs/outputs.")
    units: dict[str, str] = Field(default_factory=lambda: dict(MODEL_UNITS), description="Units of every signal.")
    rate_hz: float = Field(..., gt=0, description="Control rate the model was trained at.")
    data_id: str = Field("", description="Id of the dataset the model was trained on.")
    version: str = Field("", description="Model version (assigned by the trainer).")
    train_loss: float | None = Field(None, description="Final training L_origin (model units^2).")
    test_loss: float | None = Field(None, description="Final test L_origin (model units^2).")
    hold_test_loss: float | None = Field(
        None, description="Test L_origin of predicting 'no change' (the bar to beat), model units^2."
    )
    holding_band: list[tuple[float, float]] | None = Field(
        None,
        description="The range the linear holding quantities moved in the training recordings, (low, high) each, "
        "from the episode's grasp (shared/contracts/holding.py): the grip forecast's calibration; None: none (no layout).",
    )
    grip_classifier: GripClassifier | None = Field(
        None,
        description="Whether the grip will hold over the horizon, fitted on the training recordings' ground truth "
        "(shared/model/grip.py): the grip forecast's call; None where they carry none (it falls back to holding_band).",
    )
    train_curve: list[float] = Field(default_factory=list, description="Training L_origin per epoch.")
    test_curve: list[float] = Field(default_factory=list, description="Test L_origin per epoch.")

    @property
    def input_dim(self) -> int:
        """``s, i, plan[t..t+T-1], u[t..t+T-1]`` (the plan only in a motion-aware model)."""
        return self.context_dim + self.n_muscles * self.horizon_T

    @property
    def context_control_dim(self) -> int:
        """What the search binds besides ``s_t``: ``i_t`` and the flattened plan."""
        return self.control_dim + self.plan_dim * self.horizon_T

    @property
    def context_dim(self) -> int:
        """The part of the input that is the same for every candidate sequence: ``s_t``, ``i_t``, the plan."""
        return self.contact_dim + self.context_control_dim

    @property
    def output_dim(self) -> int:
        return self.contact_dim * self.horizon_T

    @classmethod
    def from_config(cls, cfg: Config, **extra: Any) -> "ModelHeader":
        """A header for a model built from ``cfg``."""
        return cls(
            contact_dim=cfg.hand.contact_dim,
            control_dim=cfg.hand.control_dim,
            n_muscles=cfg.hand.n_muscles,
            horizon_T=cfg.model.horizon_T,
            hidden=tuple(cfg.model.hidden),
            normalised=cfg.model.normalise,
            rate_hz=cfg.control.rate_hz,
            plan_dim=len(cfg.model.plan_features),
            plan_features=tuple(cfg.model.plan_features),
            **extra,
        )

    def check_matches(self, cfg: Config) -> None:
        """Raise :class:`ModelFormatError` if this model cannot serve the configured hand."""
        want = {
            "contact_dim": cfg.hand.contact_dim,
            "control_dim": cfg.hand.control_dim,
            "n_muscles": cfg.hand.n_muscles,
            "horizon_T": cfg.model.horizon_T,
        }
        bad = [f"{k}: model has {getattr(self, k)}, config wants {v}" for k, v in want.items() if getattr(self, k) != v]
        if bad:
            raise ModelFormatError("model does not match the configured hand: " + "; ".join(bad))


def tensor_shapes(header: ModelHeader) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every tensor an artifact with this header must hold."""
    sizes = [header.input_dim, *header.hidden, header.output_dim]
    shapes: dict[str, tuple[int, ...]] = {}
    for k in range(len(sizes) - 1):
        shapes[f"linears.{k}.weight"] = (sizes[k + 1], sizes[k])
        shapes[f"linears.{k}.bias"] = (sizes[k + 1],)
        if k < len(sizes) - 2:
            for name in ("weight", "bias", "running_mean", "running_var"):
                shapes[f"norms.{k}.{name}"] = (sizes[k + 1],)
    if header.normalised:
        shapes["in_mean"] = shapes["in_std"] = (header.input_dim,)
        shapes["out_mean"] = shapes["out_std"] = (header.output_dim,)
    return shapes


def read_artifact(data: bytes | str | Path, cfg: Config | None = None) -> tuple[ModelHeader, dict[str, NDArray[np.float64]]]:
    """Read and fully validate an artifact (file path or bytes); nothing is returned half-checked.

    Checks, in order: valid safetensors; a header that parses; the header matches ``cfg`` (when
    given); every expected tensor is present with the right shape and only finite values.
    """
    from safetensors import SafetensorError
    from safetensors.numpy import load as st_load

    try:
        raw = Path(data).read_bytes() if isinstance(data, (str, Path)) else bytes(data)
    except OSError as err:
        raise ModelFormatError(f"cannot read model file: {err}") from None
    try:
        tensors = st_load(raw)
        meta = _read_metadata(raw)
    except (SafetensorError, ValueError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ModelFormatError(f"not a valid safetensors model file: {err}") from None
    if HEADER_KEY not in meta:
        raise ModelFormatError(f"model file has no {HEADER_KEY!r} header in its metadata")
    try:
        header = ModelHeader.model_validate_json(meta[HEADER_KEY])
    except ValidationError as err:
        raise ModelFormatError(f"model header is invalid: {err}") from None
    if header.format_version != FORMAT_VERSION:
        raise ModelFormatError(f"model format_version {header.format_version}, this software reads {FORMAT_VERSION}")
    if cfg is not None:
        header.check_matches(cfg)
    expected = tensor_shapes(header)
    missing = sorted(set(expected) - set(tensors))
    if missing:
        raise ModelFormatError(f"model file lacks tensors: {', '.join(missing)}")
    weights: dict[str, NDArray[np.float64]] = {}
    for name, shape in expected.items():
        arr = np.asarray(tensors[name], dtype=np.float64)
        if arr.shape != shape:
            raise ModelFormatError(f"tensor {name} has shape {arr.shape}, header implies {shape}")
        if not np.all(np.isfinite(arr)):
            raise ModelFormatError(f"tensor {name} holds non-finite values")
        weights[name] = arr
    if header.normalised and (np.any(weights["in_std"] <= 0) or np.any(weights["out_std"] <= 0)):
        raise ModelFormatError("normalisation std must be positive")
    return header, weights


def _read_metadata(raw: bytes) -> dict[str, str]:
    # The safetensors layout: 8-byte little-endian header length, then a JSON header whose
    # "__metadata__" entry holds the string map. safetensors.numpy.load drops the metadata.
    if len(raw) < 8:
        raise ValueError("file too short")
    n = int.from_bytes(raw[:8], "little")
    if n <= 0 or 8 + n > len(raw):
        raise ValueError("bad header length")
    head = json.loads(raw[8 : 8 + n].decode("utf-8"))
    meta = head.get("__metadata__") or {}
    if not isinstance(meta, dict):
        raise ValueError("metadata is not a map")
    return meta


def write_artifact(path: str | Path, header: ModelHeader, tensors: dict[str, NDArray[Any]]) -> Path:
    """Write an artifact atomically (temp file + rename): a reader never sees half a model."""
    from safetensors.numpy import save as st_save

    expected = tensor_shapes(header)
    for name, shape in expected.items():
        if name not in tensors or tuple(np.shape(tensors[name])) != shape:
            raise ModelFormatError(f"tensor {name} missing or not of shape {shape}")
    data = {k: np.ascontiguousarray(np.asarray(tensors[k], dtype=np.float32)) for k in expected}
    blob = st_save(data, metadata={HEADER_KEY: header.model_dump_json()})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_bytes(blob)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk must not keep half a model (and the space)
        raise
    tmp.replace(path)
    return path


@dataclass(frozen=True)
class FoldedNetwork:
    """f with BatchNorm, normalisation and sigmoid scaling folded: inference in a few matmuls.

    ``hidden_AT[k]`` is ``(in, out)`` so a batch of row vectors multiplies from the left;
    the first layer is split into the part that sees ``(s_t, i_t)`` (constant across the
    optimiser's candidates, so computed once per step) and the part that sees ``u_seq``.
    """

    header: ModelHeader
    A_si: NDArray[Any]  # (context_dim, h1): s_t, i_t and (a motion-aware model) the plan
    A_u: NDArray[Any]  # (n_muscles * T, h1)
    c_first: NDArray[Any]  # (h1,)
    hidden_AT: tuple[NDArray[Any], ...]  # (h_k, h_{k+1}) for the tanh layers after the first
    hidden_c: tuple[NDArray[Any], ...]
    out_AT: NDArray[Any]  # (h_last, output_dim)
    out_c: NDArray[Any]  # (output_dim,)

    @classmethod
    def from_weights(cls, header: ModelHeader, w: dict[str, NDArray[np.float64]], dtype: str = "float64") -> "FoldedNetwork":
        """Fold a validated weight dict (from :func:`read_artifact`) into tanh layers."""
        n_lin = len(header.hidden) + 1
        eps = header.bn_eps
        if header.normalised:
            in_m, in_s = w["in_mean"], w["in_std"]
            out_m, out_s = w["out_mean"], w["out_std"]
        else:
            in_m, in_s = np.zeros(header.input_dim), np.ones(header.input_dim)
            out_m, out_s = np.zeros(header.output_dim), np.ones(header.output_dim)
        As: list[NDArray[np.float64]] = []
        cs: list[NDArray[np.float64]] = []
        for k in range(n_lin):
            W, b = w[f"linears.{k}.weight"], w[f"linears.{k}.bias"]  # (out, in)
            if k == 0:
                # x_n = (x - m) / sd  ->  W x_n + b = (W / sd) x + (b - W (m / sd))
                b = b - W @ (in_m / in_s)
                W = W / in_s[None, :]
            else:
                # previous layer emits t with h = 0.5 t + 0.5  ->  W h + b = 0.5 W t + (b + 0.5 W 1)
                b = b + 0.5 * W.sum(axis=1)
                W = 0.5 * W
            if k < n_lin - 1:
                g, beta = w[f"norms.{k}.weight"], w[f"norms.{k}.bias"]
                mu, var = w[f"norms.{k}.running_mean"], w[f"norms.{k}.running_var"]
                scale = g / np.sqrt(var + eps)
                # sigmoid(a) = 0.5 tanh(a/2) + 0.5: emit t = tanh(a/2)
                W = (0.5 * scale)[:, None] * W
                b = 0.5 * (scale * (b - mu) + beta)
            else:
                W = out_s[:, None] * W
                b = out_s * b + out_m
            As.append(W.T)
            cs.append(b)
        n_si = header.context_dim
        dt = np.dtype(dtype)
        c = lambda a: np.ascontiguousarray(a, dtype=dt)  # noqa: E731
        return cls(
            header=header,
            A_si=c(As[0][:n_si]),
            A_u=c(As[0][n_si:]),
            c_first=c(cs[0]),
            hidden_AT=tuple(c(a) for a in As[1:-1]),
            hidden_c=tuple(c(b) for b in cs[1:-1]),
            out_AT=c(As[-1]),
            out_c=c(cs[-1]),
        )

    @classmethod
    def load(cls, path: str | Path | bytes, cfg: Config | None = None, dtype: str = "float64") -> "FoldedNetwork":
        """Read, validate and fold an artifact."""
        header, w = read_artifact(path, cfg)
        return cls.from_weights(header, w, dtype)

    def context(self, i_t: NDArray[Any], plan: NDArray[Any] | None = None) -> NDArray[np.float64]:
        """``i_t`` as the search binds it: followed by the plan ``(T, plan_dim)`` in a motion-aware
        model (a plan is required there, and refused by a model without one)."""
        h = self.header
        i = np.asarray(i_t, dtype=np.float64).ravel()
        if h.plan_dim == 0:
            if plan is not None:
                raise ValueError("this model takes no plan")
            return i
        if plan is None:
            raise ValueError(f"this motion-aware model needs the arm's plan ({h.horizon_T} x {h.plan_dim})")
        p = np.asarray(plan, dtype=np.float64)
        if p.shape != (h.horizon_T, h.plan_dim):
            raise ValueError(f"plan must be ({h.horizon_T}, {h.plan_dim}), got {p.shape}")
        return np.concatenate([i, p.ravel()])

    def predict(
        self, s_t: NDArray[Any], i_t: NDArray[Any], u_seq: NDArray[Any], plan: NDArray[Any] | None = None
    ) -> NDArray[Any]:
        """s[t+1..t+T] as ``(..., T, contact_dim)`` for ``u_seq (..., T, n_muscles)``; plain, not fast.
        ``plan (T, plan_dim)``: the arm's plan, for a motion-aware model."""
        h = self.header
        u = np.asarray(u_seq, dtype=self.A_u.dtype)
        lead = u.shape[:-2]
        flat = u.reshape(-1, h.horizon_T * h.n_muscles)
        ctx = np.asarray(i_t).ravel() if len(np.asarray(i_t).ravel()) == h.context_control_dim else self.context(i_t, plan)
        si = np.concatenate([np.asarray(s_t).ravel(), ctx]).astype(self.A_u.dtype)
        t = np.tanh(flat @ self.A_u + (si @ self.A_si + self.c_first))
        for A, c in zip(self.hidden_AT, self.hidden_c):
            t = np.tanh(t @ A + c)
        y = t @ self.out_AT + self.out_c
        return y.reshape(*lead, h.horizon_T, h.contact_dim)
