"""The policy object: explicit per-episode state, batched stepping, checkpoints.

    policy = AtlasPolicy.from_checkpoint(path)            # or .from_preset("tiny") / .default()
    state = policy.new_state([EpisodeSpec(...), ...])     # B fresh episodes
    out = policy.step(state, [Observation(...), ...])     # one observation per episode (own step each)
    out.actions                                            # float32 [B, 16, 7], unnormalised
    state = out.state

`step` is pure with respect to `state` (it returns a new one). Diffusion noise is drawn from a
generator seeded by (episode seed, step), so an episode gets the same actions whether it is stepped
alone or batched with others.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checkpoint import CheckpointError, load_weights, read_config, save_checkpoint
from .config import INFERENCE_FIELDS, AtlasConfig, get_preset
from .layers import PRECISIONS
from .loading import build_network, empty_network
from .network import AtlasVLA, Conditions, MemoryState, StepBatch
from .normalize import ACTION_NAMES, ActionStats
from .preprocess import intrinsics_matrix, preprocess_frames
from .runtime import Runtime, TorchRuntime
from .tokenizer import ByteTokenizer, TextTokenizer, tokenizer_for
from .world_memory import voxel_centres

log = logging.getLogger(__name__)


@functools.lru_cache(maxsize=256)  # once per distinct instruction (and tokenizer), not once per episode
def _warn_if_cut(instruction: str, max_text_tokens: int, tokenizer: TextTokenizer | None = None) -> None:
    """The tokenizer (the byte one if None) keeps only `max_text_tokens` tokens: say so, with what the
    model sees of the instruction, instead of cutting silently."""
    msg = (tokenizer or ByteTokenizer()).cut_message(instruction, max_text_tokens)
    if msg is not None:
        log.warning("%s", msg)


DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "tiny-pick-place"

__all__ = [
    "AtlasPolicy",
    "EpisodeSpec",
    "Observation",
    "PolicyState",
    "StepOutput",
    "CheckpointError",
    "DEFAULT_CHECKPOINT",
]


@dataclass(frozen=True)
class EpisodeSpec:
    """Per-episode constants, fixed at StartEpisode."""

    instruction: str
    fx: float  # intrinsics of the frames as sent, pixels
    fy: float
    cx: float
    cy: float
    width: int  # pixels
    height: int
    hand_to_camera: np.ndarray  # [4, 4] T_h2e: camera pose in the end-effector frame, metres
    seed: int = 0


@dataclass
class Observation:
    rgb: np.ndarray  # uint8 [H, W, 3], RGB, H x W = the spec's height x width
    ee_pose: np.ndarray  # float [4, 4] end-effector pose, base frame, metres
    gripper: float  # [0, 1], 0 open
    step: int  # environment step t (0 = first frame)
    depth: np.ndarray | None = None  # float32 [H, W] metres, 0 / nan = missing; None = estimate it


@dataclass
class PolicyState:
    memory: MemoryState
    text_ids: torch.Tensor  # int64 [B, Lt]
    text_mask: torch.Tensor  # bool [B, Lt]
    K: torch.Tensor  # float64 [B, 3, 3] intrinsics of the frames as sent
    size: torch.Tensor  # int64 [B, 2] (width, height) of the frames as sent
    hand_to_camera: torch.Tensor  # float32 [B, 4, 4]
    seed: torch.Tensor  # int64 [B]
    step: torch.Tensor  # int64 [B] last step observed, -1 before the first

    @property
    def batch_size(self) -> int:
        return self.seed.shape[0]

    @staticmethod
    def stack(states: list["PolicyState"]) -> "PolicyState":
        """Episodes side by side, in order: the inverse of `unstack`."""

        def cat(name: str) -> torch.Tensor:
            return torch.cat([getattr(s, name) for s in states])

        return PolicyState(
            memory=MemoryState.cat([s.memory for s in states]),
            text_ids=cat("text_ids"),
            text_mask=cat("text_mask"),
            K=cat("K"),
            size=cat("size"),
            hand_to_camera=cat("hand_to_camera"),
            seed=cat("seed"),
            step=cat("step"),
        )

    def select(self, idx: torch.Tensor | slice) -> "PolicyState":
        return PolicyState(
            **{
                f.name: getattr(self, f.name).select(idx) if f.name == "memory" else getattr(self, f.name)[idx]
                for f in fields(self)
            }
        )

    def unstack(self) -> list["PolicyState"]:
        return [self.select(slice(i, i + 1)) for i in range(self.batch_size)]

    def detach(self) -> "PolicyState":
        s = self.select(slice(None))
        s.memory = self.memory.detach()
        return s


@dataclass
class StepOutput:
    actions: np.ndarray  # float32 [B, chunk, 7] ([B, 0, 7] when no episode sampled)
    sampled: np.ndarray  # bool [B]: the episodes whose row of `actions` is a chunk
    state: PolicyState
    world_tokens: np.ndarray  # int64 [B]
    world_anchored: np.ndarray  # int64 [B]
    ego_entries: np.ndarray  # int64 [B]
    preprocess_ms: float
    model_ms: float


@dataclass
class Observed:
    """`AtlasPolicy.observe`'s result, what `act` samples the chunks from."""

    output: StepOutput  # the step's output less the actions
    cond: Conditions  # (C_ego, C_world) of the episodes that sample, in their order
    steps: list[int]  # each episode's environment step (seeds its noise)
    seeds: list[int]
    t_model: float  # perf_counter() when the model started (model_ms counts from it)


def _dtype(precision: str) -> torch.dtype:
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
    return PRECISIONS[precision]


def noise_for(seed: int, step: int, shape: tuple[int, ...]) -> torch.Tensor:
    """Initial DDIM noise of one episode's step, independent of batching."""
    g = torch.Generator().manual_seed((int(seed) * 1_000_003 + int(step) * 7919) % (2**63 - 1))
    return torch.randn(shape, generator=g)


def preprocess(cfg: AtlasConfig, state: PolicyState, obs: list[Observation], device: torch.device) -> StepBatch:
    """One observation per episode -> the network's input: each frame through `preprocess_frames`
    (the function training uses too), then batched as tensors on `device`. Everything per episode is gathered
    into numpy first and becomes a tensor by one `from_numpy` each: on the serving path this runs right after
    the model has had the core (cold caches), where every torch call costs several times its hot-loop time."""
    S = cfg.image_size
    B = len(obs)
    imgs = np.empty((B, S, S, 3), np.uint8)
    depth = np.zeros((B, S, S), np.float32)
    has = np.zeros(B, bool)
    Ks = state.K.numpy().copy()  # float64 [B, 3, 3], of the frames as sent
    ee = np.empty((B, 4, 4), np.float32)
    gripper = np.empty(B, np.float32)
    step = np.empty(B, np.int64)
    for i, o in enumerate(obs):
        f = preprocess_frames(o.rgb[None], None if o.depth is None else o.depth[None], Ks[i], S)
        imgs[i] = f.rgb[0]
        if f.depth is not None:
            depth[i] = f.depth[0]
            has[i] = True
        Ks[i] = f.K
        ee[i] = o.ee_pose
        gripper[i] = float(o.gripper)
        step[i] = int(o.step)
    on = (lambda a: torch.from_numpy(a)) if device.type == "cpu" else (lambda a: torch.from_numpy(a).to(device))
    here = (lambda t: t) if device.type == "cpu" else (lambda t: t.to(device))  # the state's tensors: on device
    # [0, 1] by float32 division (correctly rounded, as torch's div_); NHWC memory seen as [B, 3, S, S]
    image = on(np.divide(imgs, np.float32(255.0), dtype=np.float32)).permute(0, 3, 1, 2)
    return StepBatch(
        image=image,
        depth=on(depth),
        has_depth=on(has),
        K=on(Ks.astype(np.float32)),
        hand_to_camera=here(state.hand_to_camera),
        ee_pose=on(ee),
        gripper=on(gripper),
        step=on(step),
        text_ids=here(state.text_ids),
        text_mask=here(state.text_mask),
    )


class AtlasPolicy:
    """A network with its action statistics and checkpoint id, stepped per episode batch. ``runtime`` runs the
    network's compute parts (runtime.py): the network's own modules by default, ONNX Runtime's graphs from
    ``onnx_runtime.attach_onnx``."""

    def __init__(
        self,
        model: AtlasVLA,
        stats: ActionStats,
        checkpoint_id: str,
        device: str = "cpu",
        runtime: Runtime | None = None,
    ) -> None:
        self.model = model.to(device).eval()
        self.config: AtlasConfig = model.cfg
        self.stats = stats
        self.checkpoint_id = checkpoint_id
        self.device = torch.device(device)
        self.runtime: Runtime = TorchRuntime(self.model) if runtime is None else runtime

    # ---- construction --------------------------------------------------------------------------
    @classmethod
    def from_config(
        cls,
        cfg: AtlasConfig,
        stats: ActionStats | None = None,
        seed: int = 0,
        device: str = "cpu",
        precision: str = "float32",
    ) -> "AtlasPolicy":
        """An untrained policy (its modules initialised from `seed`), except what `cfg.openvla_weights` provides:
        OpenVLA's towers, projector and LLM, read shard by shard straight into `precision` on `device`."""
        model = build_network(cfg, _dtype(precision), device, seed)
        return cls(model, stats or ActionStats.default(), f"untrained:{cfg.preset}:{seed}", device)

    @classmethod
    def from_preset(
        cls, name: str = "tiny", seed: int = 0, device: str = "cpu", precision: str = "float32", **overrides: Any
    ) -> "AtlasPolicy":
        """`from_config` of a preset with config overrides, e.g. ("paper", openvla_weights="/models/openvla-7b").
        With `openvla_weights`, the sizes the folder fixes (widths, depths, vocabulary: `openvla.folder_sizes`)
        are read from it unless overridden, so a release of other depths loads too (checked: `check_fits`)."""
        folder = overrides.pop("openvla_weights", "")
        if folder:
            from .openvla import config_for

            cfg = config_for(folder, name, **overrides)
        else:
            cfg = get_preset(name, **overrides)
        return cls.from_config(cfg, seed=seed, device=device, precision=precision)

    @classmethod
    def from_checkpoint(
        cls,
        folder: str | Path,
        device: str = "cpu",
        ablations: list[str] | tuple[str, ...] = (),
        overrides: dict[str, Any] | None = None,
        precision: str = "float32",
    ) -> "AtlasPolicy":
        """A trained checkpoint (one model.safetensors, or shards + index), each tensor read straight into its
        place: the compute modules in `precision`, the rest float32, on `device`.
        overrides: new values of config fields that shape no weights (INFERENCE_FIELDS: `cfg_scale`,
        `noise_scale`, `ddim_steps`, `ddim_spacing`, `execute_steps`); ValueError for any other field."""
        other = sorted(set(overrides or {}) - INFERENCE_FIELDS)
        if other:
            raise ValueError(f"{other} shape the weights; overrides may set only {sorted(INFERENCE_FIELDS)}")
        cfg, stats = read_config(folder)
        if ablations:
            cfg = cfg.with_ablations(list(ablations))
        if overrides:
            cfg = cfg.replace(**overrides)
        model = empty_network(cfg, _dtype(precision))  # every parameter on meta until its tensor is read
        ckpt_id = load_weights(folder, model, device)
        return cls(model, stats, ckpt_id, device)

    @classmethod
    def default(cls, device: str = "cpu") -> "AtlasPolicy":
        """The bundled trained checkpoint if present, else an untrained `tiny`."""
        if (DEFAULT_CHECKPOINT / "model.safetensors").is_file():
            return cls.from_checkpoint(DEFAULT_CHECKPOINT, device)
        return cls.from_preset("tiny", device=device)

    @property
    def precision(self) -> str:
        """The compute precision: "float32", or "bfloat16" (the vision towers, projector, LLM, retrievals and
        DiT store one bfloat16 copy of their weights and run in it; camera geometry, back-projection and both
        memories stay float32: docs/model.md, "Precision")."""
        return next(k for k, v in PRECISIONS.items() if v == self.model.compute_dtype)

    def set_precision(self, name: str) -> "AtlasPolicy":
        """Cast the compute modules' weights to `name` in place (bfloat16 -> float32 does not restore the bits
        bfloat16 rounded away; load the checkpoint again for those)."""
        self.model.set_compute_dtype(_dtype(name))
        return self

    def compile(self, mode: str | None = None, backend: str = "inductor") -> "AtlasPolicy":
        """The DDIM loop's denoiser call through torch.compile (`AtlasVLA.compile_denoiser`; CUDA graphs on CUDA)."""
        self.model.compile_denoiser(mode, backend)
        return self

    @property
    def weight_bytes(self) -> int:
        """Bytes of the model's parameters and buffers as held."""
        return sum(t.numel() * t.element_size() for t in self.model.state_dict().values())

    def save(self, folder: str | Path, meta: dict[str, Any] | None = None) -> Path:
        return save_checkpoint(folder, self.model, self.config, self.stats, meta)

    # ---- description -----------------------------------------------------------------------------
    def action_space(self) -> dict[str, Any]:
        return {
            "names": list(ACTION_NAMES),
            "mode": "delta_ee",
            "frame": "base",
            "rotation": "rotation_vector",
            "gripper": "0=open,1=close (binary)",
            "low": list(self.stats.q01),
            "high": list(self.stats.q99),
        }

    # ---- state -----------------------------------------------------------------------------------
    def new_state(self, specs: list[EpisodeSpec]) -> PolicyState:
        B = len(specs)
        tok = tokenizer_for(self.config)  # the byte one, or the weights folder's LLaMA tokenizer + prompt
        for s in specs:
            _warn_if_cut(s.instruction, self.config.max_text_tokens, tok)
        ids, mask = tok.batch([s.instruction for s in specs], self.config.max_text_tokens)
        K = torch.zeros(B, 3, 3, dtype=torch.float64)
        for i, s in enumerate(specs):
            K[i] = torch.from_numpy(intrinsics_matrix(s.fx, s.fy, s.cx, s.cy))
        return PolicyState(
            memory=self.model.empty_memory(B, self.device),
            text_ids=ids.to(self.device),
            text_mask=mask.to(self.device),
            K=K,
            size=torch.tensor([[s.width, s.height] for s in specs], dtype=torch.long),
            hand_to_camera=torch.from_numpy(np.stack([np.asarray(s.hand_to_camera, np.float32) for s in specs])).to(
                self.device
            ),
            seed=torch.tensor([int(s.seed) for s in specs], dtype=torch.long),
            step=torch.full((B,), -1, dtype=torch.long),
        )

    def reset_slot(self, state: PolicyState, i: int, spec: EpisodeSpec) -> PolicyState:
        """A new episode in slot i of a batched state; other slots untouched."""
        parts = state.unstack()
        parts[i] = self.new_state([spec])
        return PolicyState.stack(parts)

    # ---- stepping --------------------------------------------------------------------------------
    @torch.no_grad()
    def step(self, state: PolicyState, obs: list[Observation], sample: bool | Sequence[bool] = True) -> StepOutput:
        """One observation per episode -> actions and the new state: `observe`, then `act`. `sample` says, for
        all episodes or per episode, whether an action chunk is wanted: both memories are updated for every
        episode, the retrievals and the DDIM loop run only for those that want a chunk. `actions` is
        [B, chunk, 7] when any episode sampled (rows of the others are zero; `sampled` marks which), else
        [B, 0, 7]."""
        return self.act(self.observe(state, obs, sample))

    @torch.no_grad()
    def observe(self, state: PolicyState, obs: list[Observation], sample: bool | Sequence[bool] = True) -> Observed:
        """The first half of `step`: both memories updated for every episode and the conditions retrieved for
        those that sample. Its `output` is the step's less the actions ([B, 0, 7]; `sampled` marks the episodes
        `act` will give a chunk), so that a caller can answer the memory-only episodes of a batch first."""
        if len(obs) != state.batch_size:
            raise ValueError(f"got {len(obs)} observations for {state.batch_size} episodes")
        B = len(obs)
        want = np.full(B, bool(sample)) if isinstance(sample, bool) else np.asarray(list(sample), dtype=bool)
        if want.shape != (B,):
            raise ValueError(f"sample has {want.size} flags for {B} episodes")
        t0 = time.perf_counter()
        batch = preprocess(self.config, state, obs, self.device)
        t1 = time.perf_counter()
        need = torch.from_numpy(want).to(self.device)
        cond, mem, _ = self.model.observe(state.memory, batch, need=need, parts=self.runtime.parts)
        new = PolicyState(
            memory=mem,
            text_ids=state.text_ids,
            text_mask=state.text_mask,
            K=state.K,
            size=state.size,
            hand_to_camera=state.hand_to_camera,
            seed=state.seed,
            step=batch.step.cpu(),
        )
        tokens = mem.world.num_tokens().cpu().numpy().astype(np.int64)
        anchored = (mem.world.anchored & mem.world.occupied()).sum(1).cpu().numpy().astype(np.int64)
        entries = mem.ego.filled().cpu().numpy().astype(np.int64)
        no_actions = np.zeros((B, 0, self.config.action_dim), np.float32)
        ms = (t1 - t0) * 1e3, (time.perf_counter() - t1) * 1e3
        out = StepOutput(no_actions, want, new, tokens, anchored, entries, *ms)
        seeds = [int(state.seed[i]) for i in range(B)]
        return Observed(out, cond, [int(o.step) for o in obs], seeds, t1)

    @torch.no_grad()
    def act(self, observed: Observed) -> StepOutput:
        """The second half of `step`: the chunks of the episodes that sample (the DDIM loop on their
        conditions, seeded noise), unnormalised; the step's output with them and its whole model time."""
        c, out = self.config, observed.output
        want = out.sampled
        B = want.shape[0]
        if want.any():
            rows = np.flatnonzero(want)
            noise = c.noise_scale * torch.stack(
                [noise_for(observed.seeds[i], observed.steps[i], (c.chunk_len, c.action_dim)) for i in rows]
            ).to(self.device)
            chunks = self.stats.unnormalize(self.runtime.parts.sample(observed.cond, noise).cpu().numpy())
            actions = np.zeros((B, c.chunk_len, c.action_dim), np.float32)
            actions[rows] = chunks
        else:
            actions = np.zeros((B, 0, c.action_dim), np.float32)
        return StepOutput(
            actions=actions.astype(np.float32),
            sampled=want,
            state=out.state,
            world_tokens=out.world_tokens,
            world_anchored=out.world_anchored,
            ego_entries=out.ego_entries,
            preprocess_ms=out.preprocess_ms,
            model_ms=(time.perf_counter() - observed.t_model) * 1e3,
        )

    def world_map(self, state: PolicyState, i: int = 0) -> dict[str, Any]:
        """Episode i's world memory as drawable arrays (voxel centres, base frame)."""
        w = state.memory.world
        occ = w.key[i] >= 0
        keys = w.key[i][occ]
        if self.config.no_world_update:  # naive accumulation: entries are tokens, not voxels
            centres = w.centroid[i][occ].float()
        else:
            centres = voxel_centres(keys, self.config.voxel_size)
        return {
            "centers": centres.cpu().numpy().astype(np.float32),
            "centroids": w.centroid[i][occ].float().cpu().numpy(),
            "weights": w.weight[i][occ].float().cpu().numpy(),
            "last_seen": w.last_seen[i][occ].cpu().numpy().astype(np.int64),
            "anchored": w.anchored[i][occ].cpu().numpy().astype(bool),
            "voxel_size": float(self.config.voxel_size),
            "capacity": int(self.config.world_capacity),
        }
