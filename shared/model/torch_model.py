"""The predictive model f in torch (paper §III-B): training-side only; imports torch.

``s[t+1..t+T] = f(s_t, i_t, u[t..t+T-1])``: a fully connected network, five layers counting
input and output (61 -> 100 -> 100 -> 100 -> 130 with the paper's dims), BatchNorm then Sigmoid
after every layer but the last. (choice) Inputs and outputs are standardised with the training
data's statistics, kept as buffers so that the module still takes and returns model units.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.model.predictive_model import (
    FoldedNetwork,
    ModelFormatError,
    ModelHeader,
    read_artifact,
    tensor_shapes,
    write_artifact,
)


class PredictiveModel(nn.Module):
    """f: ``(s_t, i_t, u_seq)`` flattened to one input row -> ``s[t+1..t+T]`` flattened."""

    def __init__(self, input_dim: int, output_dim: int, hidden: tuple[int, ...], bn_eps: float = 1e-5):
        super().__init__()
        sizes = [input_dim, *hidden, output_dim]
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.norms = nn.ModuleList(nn.BatchNorm1d(h, eps=bn_eps) for h in hidden)
        self.register_buffer("in_mean", torch.zeros(input_dim))
        self.register_buffer("in_std", torch.ones(input_dim))
        self.register_buffer("out_mean", torch.zeros(output_dim))
        self.register_buffer("out_std", torch.ones(output_dim))

    @classmethod
    def from_config(cls, cfg: Config) -> "PredictiveModel":
        return cls(cfg.model_input_dim, cfg.model_output_dim, tuple(cfg.model.hidden))

    def set_normalisation(self, x: torch.Tensor, y: torch.Tensor, min_std: float = 1e-3) -> None:
        """Standardise by the statistics of training inputs ``x`` and targets ``y``."""
        with torch.no_grad():
            self.in_mean.copy_(x.mean(0))
            self.in_std.copy_(x.std(0).clamp_min(min_std))
            self.out_mean.copy_(y.mean(0))
            self.out_std.copy_(y.std(0).clamp_min(min_std))

    def forward_normalised(self, x: torch.Tensor) -> torch.Tensor:
        """The network in standardised output space (what training minimises, well scaled)."""
        h = (x - self.in_mean) / self.in_std
        for k, lin in enumerate(self.linears):
            h = lin(h)
            if k < len(self.norms):
                h = torch.sigmoid(self.norms[k](h))
        return h

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_normalised(x) * self.out_std + self.out_mean

    def artifact_tensors(self, normalised: bool = True) -> dict[str, np.ndarray]:
        """The named tensors an artifact stores (see :func:`grasp_stabilizer.shared.model.predictive_model.tensor_shapes`)."""
        sd = {k: v.detach().cpu().double().numpy() for k, v in self.state_dict().items() if "num_batches" not in k}
        if not normalised:
            for k in ("in_mean", "in_std", "out_mean", "out_std"):
                sd.pop(k)
        return sd

    def bn_eps(self) -> float:
        return float(self.norms[0].eps) if len(self.norms) else 1e-5


def save_model(path: str | Path, model: PredictiveModel, header: ModelHeader) -> Path:
    """Write ``model`` as a safetensors artifact with ``header``."""
    return write_artifact(path, header, model.artifact_tensors(header.normalised))


def load_torch_model(path: str | Path | bytes, cfg: Config | None = None) -> tuple[PredictiveModel, ModelHeader]:
    """Rebuild the torch module of an artifact (validated first; eval mode)."""
    header, w = read_artifact(path, cfg)
    model = PredictiveModel(header.input_dim, header.output_dim, tuple(header.hidden), header.bn_eps)
    state: dict[str, Any] = {k: torch.from_numpy(v).float() for k, v in w.items()}
    # Buffers of an un-normalised model stay at their identity defaults.
    missing, unexpected = model.load_state_dict(state, strict=False)
    wanted_missing = {k for k in missing if "num_batches" not in k} - (
        set() if header.normalised else {"in_mean", "in_std", "out_mean", "out_std"}
    )
    if unexpected or wanted_missing:  # read_artifact checked the names; this guards a layout drift
        raise ModelFormatError(f"model tensors do not fit the module: unexpected {unexpected}, missing {sorted(wanted_missing)}")
    model.eval()
    return model, header


def fold(model: PredictiveModel, header: ModelHeader, dtype: str = "float64") -> FoldedNetwork:
    """Fold a trained module directly (no file round trip)."""
    w = model.artifact_tensors(header.normalised)
    shapes = tensor_shapes(header)
    return FoldedNetwork.from_weights(header, {k: w[k] for k in shapes}, dtype)
