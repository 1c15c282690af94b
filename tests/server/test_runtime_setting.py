"""`--runtime`: onnx serves what torch serves; auto takes ONNX only from an export of the served checkpoint."""

from __future__ import annotations

import json
import logging
import threading

import numpy as np
import pytest

from atlasvla.model.onnx_runtime import runtime_of
from atlasvla.server.background import BackgroundServer
from atlasvla.server.policy_loading import PolicyLoadError, auto_workers, default_onnx_dir, load_policy
from atlasvla_client._proto import policy_pb2 as pb

from .server_helpers import actions_of, make_settings, run_stream, stub_for

pytestmark = pytest.mark.slow(seconds=48)  # its measured seconds: tests/conftest.py starts the longest files first

pytest.importorskip("onnxruntime")

TINY = dict(preset="tiny", seed=0, metrics_port=-1)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """An ONNX export of the tiny preset (seed 0), made by `--runtime onnx` on first load."""
    folder = tmp_path_factory.mktemp("onnx") / "tiny-seed0"
    policy = load_policy(make_settings(runtime="onnx", onnx_dir=str(folder), **TINY))
    assert runtime_of(policy) == "onnx" and (folder / "manifest.json").exists()
    return folder


def test_onnx_runtime_serves_the_torch_runtimes_actions(exported):
    got = {}
    for runtime in ("onnx", "torch"):
        s = make_settings(runtime=runtime, onnx_dir=str(exported), **TINY)
        with BackgroundServer(s, loader=lambda s=s: load_policy(s)) as srv:
            stub, channel = stub_for(srv.target)
            with channel:
                _, responses = run_stream(stub, seed=3, steps=3)
            got[runtime] = np.stack([actions_of(r) for r in responses])
    assert got["onnx"].shape == (3, 16, 7)
    np.testing.assert_allclose(got["onnx"], got["torch"], atol=1e-4, rtol=0)
    assert json.loads((exported / "manifest.json").read_text())["checkpoint_id"]


def test_auto_runtime_uses_an_export_of_the_served_checkpoint(exported):
    assert runtime_of(load_policy(make_settings(runtime="auto", onnx_dir=str(exported), **TINY))) == "onnx"


def test_auto_runtime_is_torch_without_an_export(tmp_path):
    assert runtime_of(load_policy(make_settings(runtime="auto", **TINY))) == "torch"
    assert runtime_of(load_policy(make_settings(runtime="auto", onnx_dir=str(tmp_path), **TINY))) == "torch"
    assert not any(tmp_path.iterdir())  # auto never exports


def test_auto_runtime_is_torch_with_one_log_line_for_another_checkpoints_export(exported, caplog):
    other = dict(TINY, seed=1)  # other weights, so another checkpoint id
    with caplog.at_level(logging.WARNING, logger="atlasvla.server"):
        policy = load_policy(make_settings(runtime="auto", onnx_dir=str(exported), **other))
    assert runtime_of(policy) == "torch"
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and str(exported) in warnings[0].getMessage()


def test_onnx_runtime_refuses_a_gpu_device(tmp_path):
    with pytest.raises(RuntimeError, match="--runtime onnx"):
        load_policy(make_settings(preset="tiny", runtime="onnx", device="cuda:0", onnx_dir=str(tmp_path)))


def test_unknown_runtime_is_refused_by_the_settings():
    with pytest.raises(ValueError, match="runtime"):
        make_settings(runtime="tensorrt")


def test_default_onnx_folder_is_per_checkpoint_under_the_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_onnx_dir("abc123") == tmp_path / "atlasvla" / "onnx" / "abc123"


def test_auto_inference_workers_are_two_for_onnx_runtime_and_one_for_torch(exported):
    onnx_policy = load_policy(make_settings(runtime="onnx", onnx_dir=str(exported), **TINY))
    torch_policy = load_policy(make_settings(runtime="torch", **TINY))
    assert auto_workers(1, cores=2)(onnx_policy) == 2
    assert auto_workers(1, cores=8)(onnx_policy) == 2  # more is not measured
    assert auto_workers(1, cores=1)(onnx_policy) == 1
    assert auto_workers(2, cores=2)(onnx_policy) == 1  # two threads each fill the two cores
    assert auto_workers(1, cores=8)(torch_policy) == 1


def test_two_onnx_workers_serve_concurrent_robots_the_actions_each_gets_alone(exported):
    """Four robots streaming at once through a server with two ONNX Runtime workers: the episodes are split over
    both workers and each robot gets exactly the chunks it gets from a one-worker server alone."""
    seeds = (21, 22, 23, 24)

    def actions(workers: int, together: bool) -> dict[int, np.ndarray]:
        s = make_settings(runtime="onnx", onnx_dir=str(exported), inference_workers=workers, **TINY)
        out: dict[int, np.ndarray] = {}
        with BackgroundServer(s, loader=lambda: load_policy(s)) as srv:
            assert srv.server.batcher.workers == workers

            def robot(seed: int) -> None:
                stub, channel = stub_for(srv.target)
                with channel:
                    _, responses = run_stream(stub, seed=seed, steps=3)
                out[seed] = np.stack([actions_of(r) for r in responses])

            if together:
                threads = [threading.Thread(target=robot, args=(seed,)) for seed in seeds]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join(120)
                homes = {srv.server.batcher.home_of(ep.episode_id) for ep in srv.server.store.episodes()}
                assert homes == {0, 1}, homes
            else:
                for seed in seeds:
                    robot(seed)
        return out

    alone, together = actions(1, together=False), actions(2, together=True)
    for seed in seeds:
        np.testing.assert_allclose(together[seed], alone[seed], atol=1e-5, rtol=0)


def test_int8_precision_is_onnx_only_and_auto_without_an_int8_export_serves_float32_torch(exported, tmp_path, caplog):
    with pytest.raises(ValueError, match="--precision int8 needs --runtime onnx or auto"):
        make_settings(runtime="torch", precision="int8")
    with pytest.raises(ValueError, match="bfloat16"):
        make_settings(runtime="onnx", precision="bfloat16")
    for folder in (tmp_path, exported):  # no export; a float32 one
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="atlasvla.server"):
            policy = load_policy(make_settings(runtime="auto", precision="int8", onnx_dir=str(folder), **TINY))
        assert runtime_of(policy) == "torch" and policy.precision == "float32"
        warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == 1 and "torch, float32" in warnings[0], warnings


def _served_info_and_actions(**settings) -> tuple[pb.ServerInfo, np.ndarray]:
    """A server with these settings: its ServerInfo and the actions of a 3-step streamed episode (seed 3)."""
    s = make_settings(**settings, **TINY)
    with BackgroundServer(s, loader=lambda: load_policy(s)) as srv:
        stub, channel = stub_for(srv.target)
        with channel:
            info = stub.GetServerInfo(pb.GetServerInfoRequest())
            _, responses = run_stream(stub, seed=3, steps=3)
    return info, np.stack([actions_of(r) for r in responses])


def test_int8_precision_exports_serves_and_reports_int8_and_float32_refuses_it(exported, tmp_path, caplog):
    folder = tmp_path / "int8"
    info, int8 = _served_info_and_actions(runtime="onnx", precision="int8", onnx_dir=str(folder))  # exports there
    assert (info.runtime, info.precision) == ("onnx", "int8")
    assert json.loads((folder / "manifest.json").read_text())["precision"] == "int8"
    info32, float32 = _served_info_and_actions(runtime="onnx", onnx_dir=str(exported))
    assert (info32.runtime, info32.precision) == ("onnx", "float32")
    arm = float32[..., :6]
    diff = np.abs(int8[..., :6] - arm).max()
    assert 0 < diff < 0.05 * max(1.0, float(np.abs(arm).max())), diff  # int8 ran, and stayed close
    with pytest.raises(PolicyLoadError, match="is int8, float32 was asked"):
        load_policy(make_settings(runtime="onnx", onnx_dir=str(folder), **TINY))
    with caplog.at_level(logging.WARNING, logger="atlasvla.server"):
        assert runtime_of(load_policy(make_settings(runtime="auto", onnx_dir=str(folder), **TINY))) == "torch"
    assert any("int8" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    s_auto = make_settings(runtime="auto", precision="int8", onnx_dir=str(folder), **TINY)
    assert runtime_of(load_policy(s_auto)) == "onnx"  # auto takes an int8 export when int8 is asked for


def test_the_default_int8_folder_is_beside_the_float32_one(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_onnx_dir("abc123", "int8") == tmp_path / "atlasvla" / "onnx" / "abc123-int8"
