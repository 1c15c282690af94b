"""`--runtime onnx`: the service steps through ONNX Runtime and answers what the torch runtime answers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from atlasvla.server.background import BackgroundServer
from atlasvla.server.lifecycle import default_onnx_dir, load_policy

from .server_helpers import actions_of, make_settings, run_stream, stub_for

pytest.importorskip("onnxruntime")


def test_onnx_runtime_serves_the_torch_runtimes_actions(tmp_path):
    settings = dict(preset="tiny", seed=0, metrics_port=-1)
    onnx = make_settings(runtime="onnx", onnx_dir=str(tmp_path / "onnx"), **settings)
    torch_ = make_settings(runtime="torch", **settings)
    got = {}
    for name, s in (("onnx", onnx), ("torch", torch_)):
        with BackgroundServer(s, loader=lambda s=s: load_policy(s)) as srv:
            stub, channel = stub_for(srv.target)
            with channel:
                _, responses = run_stream(stub, seed=3, steps=3)
            got[name] = np.stack([actions_of(r) for r in responses])
    assert got["onnx"].shape == (3, 16, 7)
    np.testing.assert_allclose(got["onnx"], got["torch"], atol=1e-4, rtol=0)
    manifest = json.loads((tmp_path / "onnx" / "manifest.json").read_text())
    assert manifest["checkpoint_id"]


def test_onnx_runtime_refuses_a_gpu_device(tmp_path):
    with pytest.raises(RuntimeError, match="--runtime onnx"):
        load_policy(make_settings(preset="tiny", runtime="onnx", device="cuda:0", onnx_dir=str(tmp_path)))


def test_unknown_runtime_is_refused_by_the_settings():
    with pytest.raises(ValueError, match="runtime"):
        make_settings(runtime="tensorrt")


def test_default_onnx_folder_is_per_checkpoint_under_the_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_onnx_dir("abc123") == tmp_path / "atlasvla" / "onnx" / "abc123"
