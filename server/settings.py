"""Server settings: command-line flags over ``ATLASVLA_*`` environment variables over defaults.

Every field can be set as an environment variable with the ``ATLASVLA_`` prefix (``ATLASVLA_PORT=50051``,
``ATLASVLA_MAX_BATCH=8``, ``ATLASVLA_TLS_CERT=/certs/tls.crt`` ...) or as the matching ``atlasvla serve`` flag
(``--port``, ``--max-batch``, ``--tls-cert``); a flag given on the command line wins over the environment.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
from pathlib import Path
from typing import Any, Optional

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["ServerSettings", "load_auth_tokens", "add_settings_arguments", "settings_from_args"]

MiB = 1024 * 1024


class ServerSettings(BaseSettings):
    """All knobs of ``atlasvla serve``. Times in seconds unless the name ends in ``_ms``."""

    model_config = SettingsConfigDict(env_prefix="ATLASVLA_", extra="ignore", frozen=True)

    host: str = Field("127.0.0.1", description="address to bind (0.0.0.0 in containers)")
    port: int = Field(50051, ge=0, le=65535, description="gRPC port; 0 picks a free port (printed and logged)")
    metrics_port: int = Field(
        9464, ge=-1, le=65535, description="Prometheus /metrics port; 0 picks a free port, -1 disables"
    )
    metrics_host: Optional[str] = Field(None, description="address for /metrics (default: same as --host)")
    checkpoint: Optional[str] = Field(None, description="checkpoint directory (safetensors + json)")
    preset: Optional[str] = Field(None, description="serve an untrained preset instead of a checkpoint, e.g. tiny")
    openvla_weights: Optional[str] = Field(
        None,
        description="local folder of the OpenVLA-7B release as downloaded (config.json, the safetensors shards and "
        "their index, tokenizer.json): serve the paper preset built on its towers, projector and LLaMA-2 backbone "
        "(alone it implies --preset paper; refused with another preset and with --checkpoint, whose trained weights "
        "stand alone). Give --precision bfloat16 with it: about 18 GB of weights, float32 twice that",
    )
    seed: int = Field(0, description="init seed for --preset")
    max_episodes: int = Field(
        64,
        ge=1,
        description="concurrent episodes held at most (RESOURCE_EXHAUSTED beyond); lowered at start to what fits in "
        "--memory-budget-bytes (logged, and the gauge atlasvla_episode_limit)",
    )
    memory_budget_bytes: int = Field(
        0,
        ge=0,
        description="bytes the episodes' states may take in all (each episode holds its world memory and ego bank: "
        "about 1 MB with tiny, 35 MB with paper); 0 = measured once the model is loaded: the memory available (CPU: "
        "MemAvailable, or the cgroup limit's headroom when lower; CUDA: the device's free memory) minus a reserve "
        "of 10 percent, at least 1 GiB, for the steps' activations",
    )
    episode_idle_timeout_s: float = Field(300.0, gt=0, description="an episode without a call expires after this")
    max_batch: int = Field(8, ge=1, description="episodes stepped together in one forward pass at most")
    max_batch_wait_ms: float = Field(
        2.0, ge=0, description="longest time the first step of a batch waits for more episodes"
    )
    # 1 by default, for small machines shared with other work; raise it on machines with more cores.
    threads: int = Field(1, ge=1, description="torch intra-op threads of each inference worker")
    inference_workers: int = Field(
        0,
        ge=0,
        description="inference worker threads sharing the model; each batches its own episodes, so batches of "
        "different episodes run at once. 0 = auto: with ONNX Runtime (which releases the GIL) as many as the cores "
        "hold at --threads each, at most 2; with torch 1 (its small ops hold the GIL, two workers were slower)",
    )
    runtime: str = Field(
        "auto",
        pattern=r"^(auto|torch|onnx)$",
        description="per-step inference runtime: onnx (ONNX Runtime for vision, backbone, retrieval and the DiT; "
        "the memory updates stay in torch; exported into --onnx-dir when it holds no export), torch, or auto: onnx "
        "when --onnx-dir holds an export of the served checkpoint (the image ships one of the bundled checkpoint), "
        "else torch",
    )
    precision: str = Field(
        "float32",
        pattern=r"^(float32|bfloat16|int8)$",
        description="compute precision: bfloat16 (torch runtime, cpu or cuda) builds the model with one bfloat16 "
        "copy of its compute modules' weights (camera geometry and both memories stay float32; docs/model.md), faster "
        "on CPUs with AMX / AVX512-BF16 and on GPUs, actions then differ from float32 by about 1e-3; int8 "
        "(ONNX Runtime: the vision encoder's and backbone's GEMM weights in int8, from `atlasvla export-onnx "
        "--precision int8`, or exported so into --onnx-dir by --runtime onnx) is faster on CPUs. --runtime "
        "onnx refuses an export of the other precision; auto then serves torch in float32 and logs a warning",
    )
    warm_up: bool = Field(
        True,
        description="after loading and before reporting SERVING, run a few throwaway steps (with and without "
        "depth, one and two episodes) so the first robots do not pay the runtimes' first-call costs",
    )
    compile: bool = Field(
        False,
        description="run the DDIM loop's denoiser through torch.compile (CUDA graphs on CUDA); the first chunk of "
        "each batch size pays the compilation (during the warm-up when on). torch runtime only",
    )
    onnx_dir: Optional[str] = Field(
        None,
        description="folder of an `atlasvla export-onnx` export of the served checkpoint (--runtime onnx without it: "
        "a folder per checkpoint under $XDG_CACHE_HOME/atlasvla/onnx)",
    )
    device: str = Field(
        "cpu",
        pattern=r"^(cpu|auto|cuda(:[0-9]+)?)$",
        description="torch device of the model: cpu, cuda, cuda:N, or auto (cuda when one is visible, else cpu)",
    )
    tls_cert: Optional[str] = Field(None, description="PEM server certificate (enables TLS)")
    tls_key: Optional[str] = Field(None, description="PEM private key of --tls-cert")
    tls_client_ca: Optional[str] = Field(None, description="PEM CA bundle: require client certs signed by it (mTLS)")
    auth_tokens_file: Optional[str] = Field(
        None, description='bearer tokens: JSON {"token": "robot_id"} or lines "token robot_id"'
    )
    max_message_bytes: int = Field(8 * MiB, ge=1024, description="largest accepted request, bytes")
    drain_grace_s: float = Field(30.0, ge=0, description="on SIGTERM: longest wait for in-flight calls")
    drain_delay_s: float = Field(
        0.0, ge=0, description="on SIGTERM: keep serving existing episodes (health NOT_SERVING) this long first"
    )
    state_dir: Optional[str] = Field(
        None, description="directory for episode snapshots: written on drain, resumed by the next server on it"
    )
    snapshot_every_steps: int = Field(
        0, ge=0, description="also rewrite an episode's snapshot every N steps (survives kill -9); 0 = on drain only"
    )
    expired_ids_remembered: int = Field(10000, ge=0, description="expired episode ids kept to answer 'expired'")
    log_level: str = Field("INFO", description="DEBUG, INFO, WARNING, ERROR")
    replica_name: str = Field(
        default_factory=socket.gethostname,
        pattern=r"^[!-~]+$",
        description="name sent as response metadata x-atlasvla-replica (a fleet's routing and logs)",
    )

    @model_validator(mode="before")
    @classmethod
    def _openvla_implies_paper(cls, values: Any) -> Any:
        """``--openvla-weights`` alone serves the paper preset: the preset is set to ``paper``."""
        if isinstance(values, dict) and values.get("openvla_weights") and not values.get("preset"):
            if not values.get("checkpoint"):
                return {**values, "preset": "paper"}
        return values

    @model_validator(mode="after")
    def _check(self) -> "ServerSettings":
        if self.openvla_weights and self.checkpoint:
            raise ValueError(
                "give either --openvla-weights or --checkpoint, not both: a trained paper checkpoint holds all its "
                "weights, --openvla-weights builds the untrained paper preset on OpenVLA-7B's"
            )
        if self.openvla_weights and self.preset != "paper":
            raise ValueError(f"--openvla-weights serves the paper preset; got --preset {self.preset}")
        if self.checkpoint and self.preset:
            raise ValueError("give either --checkpoint or --preset, not both")
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ValueError("--tls-cert and --tls-key go together")
        if self.precision == "bfloat16" and self.runtime == "onnx":
            raise ValueError("--precision bfloat16 needs --runtime torch or auto (ONNX exports are float32 or int8)")
        if self.precision == "int8" and self.runtime == "torch":
            raise ValueError("--precision int8 needs --runtime onnx or auto (int8 runs in ONNX Runtime only)")
        if self.snapshot_every_steps and not self.state_dir:
            raise ValueError("--snapshot-every-steps needs --state-dir")
        if self.compile and (self.runtime == "onnx" or self.precision == "int8"):
            raise ValueError("--compile compiles the torch runtime's DDIM loop: not with --runtime onnx or int8")
        if self.tls_client_ca and not self.tls_cert:
            raise ValueError("--tls-client-ca (mTLS) needs --tls-cert and --tls-key")
        return self

    @property
    def tls(self) -> bool:
        return bool(self.tls_cert)


def load_auth_tokens(path: str | os.PathLike[str]) -> dict[str, str]:
    """Read a tokens file: a JSON object ``{"token": "robot_id", ...}`` or text lines ``token robot_id``.

    Blank lines and ``#`` comments are ignored in the text form. Raises ``ValueError`` on a malformed file.
    """
    text = Path(path).read_text(encoding="utf-8")
    stripped = text.strip()
    tokens: dict[str, str] = {}
    if stripped.startswith("{"):
        data = json.loads(stripped)
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a JSON object token -> robot id")
        for token, robot in data.items():
            if not isinstance(token, str) or not isinstance(robot, str) or not token or not robot:
                raise ValueError(f"{path}: tokens and robot ids must be non-empty strings")
            tokens[token] = robot
    else:
        for n, line in enumerate(text.splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split()
            if len(parts) != 2:
                raise ValueError(f"{path}:{n}: expected 'token robot_id'")
            tokens[parts[0]] = parts[1]
    if not tokens:
        raise ValueError(f"{path}: no tokens")
    return tokens


def add_settings_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per settings field (``--max-batch`` for ``max_batch``); defaults come from env / the model."""
    for name, field in ServerSettings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        env = "ATLASVLA_" + name.upper()
        default = field.get_default(call_default_factory=True)
        annotation = field.annotation
        kind: Any = str
        if annotation in (int, Optional[int]):
            kind = int
        elif annotation in (float, Optional[float]):
            kind = float
        help_text = f"{field.description} [env {env}; default {default}]"
        parser.add_argument(flag, dest=name, type=kind, default=None, help=help_text)


def settings_from_args(args: argparse.Namespace, **overrides: Any) -> ServerSettings:
    values = {
        name: getattr(args, name) for name in ServerSettings.model_fields if getattr(args, name, None) is not None
    }
    values.update(overrides)
    return ServerSettings(**values)
