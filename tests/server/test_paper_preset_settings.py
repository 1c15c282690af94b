"""`--openvla-weights` and `--precision bfloat16`: the settings that serve the paper preset, and how
`load_policy` builds the policy from them (one bfloat16 copy of the weights; a bad folder is one clear line)."""

from __future__ import annotations

import argparse
import json
import subprocess

import pytest
import torch

from atlasvla.model.policy import AtlasPolicy
from atlasvla.server.policy_loading import PolicyLoadError, load_policy
from atlasvla.server.serve import add_arguments
from atlasvla.server.settings import ServerSettings, settings_from_args

from .server_helpers import make_settings, run_stream, serve_command, stub_for


def _parse(*argv: str) -> ServerSettings:
    p = argparse.ArgumentParser()
    add_arguments(p)
    return settings_from_args(p.parse_args(list(argv)))


def _weight_bytes(policy: AtlasPolicy) -> int:
    return sum(t.numel() * t.element_size() for t in policy.model.state_dict().values())


def test_openvla_weights_alone_serve_the_paper_preset_from_the_flag_or_the_environment(monkeypatch, tmp_path):
    s = _parse("--openvla-weights", str(tmp_path), "--precision", "bfloat16")
    assert (s.preset, s.openvla_weights, s.precision) == ("paper", str(tmp_path), "bfloat16")
    assert _parse("--preset", "paper", "--openvla-weights", str(tmp_path)).preset == "paper"
    monkeypatch.setenv("ATLASVLA_OPENVLA_WEIGHTS", str(tmp_path))
    assert (_parse().preset, _parse().openvla_weights) == ("paper", str(tmp_path))


def test_openvla_weights_are_refused_beside_a_checkpoint_or_another_preset(tmp_path):
    with pytest.raises(ValueError, match="either --openvla-weights or --checkpoint"):
        _parse("--openvla-weights", str(tmp_path), "--checkpoint", str(tmp_path))
    with pytest.raises(ValueError, match="--openvla-weights serves the paper preset; got --preset tiny"):
        _parse("--openvla-weights", str(tmp_path), "--preset", "tiny")


def test_serving_openvla_weights_builds_the_paper_preset_in_bfloat16_from_the_folder(monkeypatch, policy, tmp_path):
    """The constructor call is recorded, not run: the real model needs OpenVLA-7B's 15 GB download (what
    `from_preset` does with these arguments is the model's tests' business)."""
    calls: list[tuple[tuple, dict]] = []

    def recorded(*args, **kw):
        calls.append((args, kw))
        return policy

    monkeypatch.setattr(AtlasPolicy, "from_preset", staticmethod(recorded))
    monkeypatch.setattr(AtlasPolicy, "set_precision", lambda self, name: pytest.fail("cast after building"))
    monkeypatch.setattr(type(policy), "precision", property(lambda self: "bfloat16"))
    settings = _parse("--openvla-weights", str(tmp_path), "--precision", "bfloat16", "--seed", "7")
    assert load_policy(settings) is policy
    assert calls == [(("paper",), dict(seed=7, device="cpu", precision="bfloat16", openvla_weights=str(tmp_path)))]


def test_a_missing_openvla_folder_ends_serve_with_one_line_and_no_traceback(tmp_path):
    missing = tmp_path / "openvla-7b"
    cmd = serve_command("--openvla-weights", str(missing), "--precision", "bfloat16", "--port", "0")
    proc = subprocess.run([*cmd, "--metrics-port", "-1"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    said = [line for line in proc.stderr.splitlines() if line.startswith("atlasvla serve:")]
    assert said == [f"atlasvla serve: could not load the policy: --openvla-weights: {missing}: not a folder"], said


def test_a_folder_that_is_not_openvla_is_refused_naming_what_is_wrong(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "llama"}))
    with pytest.raises(PolicyLoadError, match=r"--openvla-weights: .*config\.json is not OpenVLA-7B's layout"):
        load_policy(ServerSettings(openvla_weights=str(tmp_path), precision="bfloat16"))
    with pytest.raises(PolicyLoadError, match="--preset: unknown preset 'nope'"):
        load_policy(ServerSettings(preset="nope"))


def test_bfloat16_weights_are_stored_once_and_served(policy):
    s = make_settings(preset="tiny", precision="bfloat16")
    bf16 = load_policy(s)
    assert bf16.precision == "bfloat16"
    assert _weight_bytes(bf16) < 0.75 * _weight_bytes(policy)  # no float32 copy kept beside the bfloat16 one
    from atlasvla.server.background import BackgroundServer
    from atlasvla_client._proto import policy_pb2 as pb

    with BackgroundServer(s, policy=bf16) as srv:
        stub, ch = stub_for(srv.target)
        with ch:
            assert stub.GetServerInfo(pb.GetServerInfoRequest()).precision == "bfloat16"
            _, responses = run_stream(stub, seed=3, steps=2)
    assert [len(r.actions) for r in responses] == [16, 16]


def test_bfloat16_on_cuda_is_refused_by_neither_the_settings_nor_the_loader():
    s = ServerSettings(preset="tiny", precision="bfloat16", device="cuda")  # the settings take it
    if not torch.cuda.is_available():  # the only refusal is the missing device
        with pytest.raises(PolicyLoadError, match="--device cuda: torch sees no CUDA device"):
            load_policy(s)
        return
    policy = load_policy(s)  # pragma: no cover - a GPU host
    assert policy.precision == "bfloat16" and next(policy.model.parameters()).device.type == "cuda"


def test_compile_installs_the_compiled_ddim_loop_and_is_refused_beside_onnx():
    s = _parse("--compile", "true", "--runtime", "torch")
    assert s.compile is True
    policy = load_policy(s)
    assert "denoise" in vars(policy.model.denoiser)  # the compiled call in place of the method (parity: test_compile)
    with pytest.raises(ValueError, match="--compile"):
        _parse("--compile", "true", "--runtime", "onnx")
    with pytest.raises(ValueError, match="--compile"):
        _parse("--compile", "true", "--precision", "int8")
