"""Model artifacts: safetensors + JSON header, folded inference equals the torch module, bad
files and mismatched headers are refused and nothing is half-loaded."""

import json

import numpy as np
import pytest
import torch

from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.model.predictive_model import HEADER_KEY, FoldedNetwork, ModelFormatError, ModelHeader, read_artifact
from grasp_stabilizer.shared.model.torch_model import PredictiveModel, fold, load_torch_model, save_model
from tests.conftest import random_model


@pytest.fixture
def saved(tmp_path, cfg):
    model = random_model(cfg)
    header = ModelHeader.from_config(cfg, data_id="ds-1", version="v1")
    path = save_model(tmp_path / "m.safetensors", model, header)
    return model, header, path


def test_roundtrip_and_header(saved, cfg):
    model, header, path = saved
    head, weights = read_artifact(path, cfg)
    assert head == header and head.data_id == "ds-1" and head.units["C"] == "N/10"
    loaded, _ = load_torch_model(path, cfg)
    x = torch.randn(7, cfg.model_input_dim) + 1.0
    assert torch.allclose(loaded(x), model(x), atol=1e-5)


def test_file_is_not_pickle(saved):
    _, _, path = saved
    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    head = json.loads(raw[8 : 8 + n])
    assert HEADER_KEY in head["__metadata__"]
    # safetensors: an 8-byte length (whose first byte may be anything, 0x80 included), then JSON
    assert raw[8:9] == b"{"
    # a pickle opens with its protocol marker (0x80, 2-5) and ends with STOP
    assert not (raw[0] == 0x80 and raw[1] in range(2, 6) and raw.endswith(b"."))


def test_folded_network_equals_torch_eval(saved, cfg):
    model, header, path = saved
    net = FoldedNetwork.load(path, cfg, dtype="float64")
    rng = np.random.default_rng(0)
    s, i = rng.uniform(0, 1.5, 13), rng.normal(9, 0.3, 8)
    u = rng.uniform(-0.5, 2.0, (5, 10, 4))
    x = np.concatenate([np.tile(np.r_[s, i], (5, 1)), u.reshape(5, -1)], axis=1)
    want = model(torch.as_tensor(x, dtype=torch.float32)).detach().double().numpy().reshape(5, 10, 13)
    assert np.allclose(net.predict(s, i, u), want, atol=1e-4)
    # and folding the module directly gives the same network
    assert np.allclose(fold(model, header).predict(s, i, u), want, atol=1e-4)


def test_header_that_does_not_match_the_hand_is_refused(saved):
    _, _, path = saved
    other = build_config(overrides=["hand.n_loadcells=5"])
    with pytest.raises(ModelFormatError, match="contact_dim"):
        FoldedNetwork.load(path, other)
    with pytest.raises(ModelFormatError, match="horizon_T"):
        load_torch_model(path, build_config(overrides=["model.horizon_T=5"]))


@pytest.mark.parametrize("blob", [b"", b"not a model at all", b"\x10\x00\x00\x00\x00\x00\x00\x00{}"])
def test_garbage_is_refused(tmp_path, blob):
    p = tmp_path / "bad.safetensors"
    p.write_bytes(blob)
    with pytest.raises(ModelFormatError):
        FoldedNetwork.load(p)


def test_truncated_file_is_refused(saved, tmp_path):
    _, _, path = saved
    p = tmp_path / "trunc.safetensors"
    p.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(ModelFormatError):
        read_artifact(p)


def test_missing_header_and_nan_weights_are_refused(saved, tmp_path, cfg):
    from safetensors.numpy import save_file

    _, header, path = saved
    _, w = read_artifact(path)
    p = tmp_path / "nohead.safetensors"
    save_file({k: v.astype(np.float32) for k, v in w.items()}, str(p))
    with pytest.raises(ModelFormatError, match="header"):
        read_artifact(p)
    w2 = {k: v.astype(np.float32) for k, v in w.items()}
    w2["linears.1.weight"][0, 0] = np.nan
    p2 = tmp_path / "nan.safetensors"
    save_file(w2, str(p2), metadata={HEADER_KEY: header.model_dump_json()})
    with pytest.raises(ModelFormatError, match="non-finite"):
        read_artifact(p2)


def test_write_is_atomic_no_tmp_left(saved):
    _, _, path = saved
    assert not list(path.parent.glob("*.tmp"))


def test_unnormalised_model_roundtrip(tmp_path):
    cfg = build_config(overrides=["model.normalise=false"])
    model = PredictiveModel.from_config(cfg).eval()
    header = ModelHeader.from_config(cfg)
    path = save_model(tmp_path / "u.safetensors", model, header)
    net = FoldedNetwork.load(path, cfg)
    x = torch.randn(3, cfg.model_input_dim)
    want = model(x).detach().double().numpy().reshape(3, 10, 13)
    got = net.predict(x[:, :13].numpy()[0], x[:, 13:21].numpy()[0], x[:1, 21:].numpy().reshape(1, 10, 4))
    assert np.allclose(got[0], want[0], atol=1e-4)
