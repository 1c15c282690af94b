"""One frozen, validated configuration for the AtlasVLA network, with named presets.

The defaults are the `tiny` preset: a from-scratch network small enough to train and serve on a CPU.
`paper` swaps in the paper's pretrained encoders and backbone sizes.

Memory and action-expert values follow the paper's Appendix (Table "Training and model
hyperparameters"): chunk 16, DDIM 10 steps, CFG 1.5, condition dropout 0.1, world capacity 2048,
voxel 0.025 m, 2 ego-retrieval layers, 4 world-retrieval layers, 4 ego-working tokens; ego bank
length 16 (Appendix ablation "Memory length"). Values the paper leaves open are our choices and say
so below (window W, decay lambda, the sizes of `tiny`, the keypoint stem and the subgoal path).

Checkpoints store every field; `checkpoint.read_config` fills fields that an older checkpoint's
config.json lacks with the values that checkpoint was trained with.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from .scheduler import SPACINGS

# Ablation switches of the paper's Table "Ablation" (plus "w/o world conditioning in the DiT").
ABLATIONS: tuple[str, ...] = (
    "world",  # w/o persistent world memory (no world tokens anywhere, C_world = null)
    "ego",  # w/o ego-working memory (bank disabled: C_ego retrieves from the current Z_ego only)
    "world_update",  # w/o spatio-temporal update: naive accumulation (no voxel fusion, no window, FIFO)
    "spatial_pe",  # w/o E_spatial in Eq. 3
    "temporal_pe",  # w/o E_temporal in Eq. 3 and Eq. 7
    "world_cond",  # w/o world-context attention in the DiT (world memory still built)
)


# LLaMA-2's context (OpenVLA's llm_max_length): every token the llama2 backbone reads must fit in it.
LLAMA2_CONTEXT = 2048

# Fields that shape no weights: how a trained network is sampled and its chunks executed. A checkpoint may be
# loaded or exported with other values of these (AtlasPolicy.from_checkpoint(overrides=...), `atlasvla export`).
INFERENCE_FIELDS: frozenset[str] = frozenset(
    {"ddim_steps", "ddim_spacing", "cfg_scale", "noise_scale", "execute_steps"}
)


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type, or out of range."""


@dataclass(frozen=True)
class AtlasConfig:
    """The network's hyperparameters; validated on construction (`ConfigError`). Defaults: `tiny`."""

    preset: str = "tiny"

    # --- observation -----------------------------------------------------------------------
    image_size: int = 128  # model input, square, pixels (frames of any size are resized)
    patch_size: int = 16  # ViT patch, pixels; tokens per frame = (image_size / patch_size)^2
    # "vit" (trained from scratch) | "openvla" (paper: OpenVLA's DINOv2-reg4 + SigLIP towers, features of their
    # second-to-last block, OpenVLA's 3-layer GELU projector as vis_proj; model/openvla.py) | "dinov2_siglip"
    # (the earlier paper encoder: plain ViTs, last-layer features, a linear vis_proj)
    vision: str = "vit"
    vision_dim: int = 128
    vision_depth: int = 4
    vision_heads: int = 4
    vision_weights: str = ""  # local folder with dinov2/ and siglip/ (HF layout): pretrained, frozen
    depth_weights: str = ""  # local Depth Anything folder (HF layout); "" = the learned depth head
    backbone_weights: str = ""  # local LLaMA folder (HF layout) for backbone="llama2"
    # local OpenVLA checkpoint folder as published (config.json, sharded safetensors + index, tokenizer): the
    # towers, the projector and the LLaMA-2 backbone load from it strictly (model/openvla.py). Needs
    # vision="openvla" and backbone="llama2"; vision_weights / backbone_weights stay empty.
    openvla_weights: str = ""
    # Ours, not in the paper: n 3D spatial-softmax keypoints of the current frame (encoders.py) added to
    # the intent queries Q_ego, relative to the end effector. For a from-scratch encoder; 0 = off
    # (`paper`, whose pretrained encoders localise already).
    keypoints: int = 8
    keypoint_stride: int = 2  # pixels per keypoint cell side (at image_size)
    depth_min_m: float = 0.02  # sensor depth outside [min, max] gets confidence 0
    depth_max_m: float = 3.0
    # For a RELATIVE Depth Anything checkpoint (config.json depth_estimation_type "relative", its output an
    # affine-invariant inverse depth): depth = depth_scale_m / output, metres (the shift is taken as 0), so
    # depth_scale_m is the depth at which the model outputs 1. 0 = none: only a metric checkpoint loads.
    depth_scale_m: float = 0.0
    # Ours: the learned depth head's second channel predicts its own |log-depth error| e (trained against the
    # actual error, detached, with this weight) and its confidence is exp(-e / 0.1) (encoders.DepthHead).
    # 0 = off: the channel is an unsupervised sigmoid confidence (checkpoints from before this field).
    depth_conf_loss_weight: float = 0.1

    # --- language / backbone (Eq. 6) -------------------------------------------------------
    backbone: str = "transformer"  # "transformer" (tiny, byte tokenizer) | "llama2" (paper, local weights)
    d_model: int = 128
    backbone_depth: int = 4
    backbone_heads: int = 4
    backbone_ffn_mult: float = 4.0
    vocab_size: int = 259  # 256 bytes + BOS, EOS, PAD
    # text tokens the backbone reads, specials and prompt included (longer instructions are cut, and logged)
    max_text_tokens: int = 48
    tokenizer: str = "bytes"  # "bytes" (byte ids, BOS/EOS/PAD 256-258) | "llama" (the weights folder's tokenizer)
    prompt: str = "raw"  # "raw" (the instruction) | "openvla" ("In: What action should the robot take to ...")
    # "text_first": [text, visual, world, proprio, queries]; "openvla" (llama2 only): [BOS, visual, text after
    # BOS, world, proprio, queries], OpenVLA's place for the image, positions counted over real tokens only
    token_order: str = "text_first"
    backbone_norm_eps: float = 1e-5  # RMSNorm epsilon of the llama2 backbone (LLaMA-2: 1e-6)
    use_proprio_token: bool = True  # S_t enters the backbone as one token (pose + gripper)

    # --- persistent world memory (Eq. 2-5) -------------------------------------------------
    world_capacity: int = 2048  # tokens per episode (Appendix)
    voxel_size: float = 0.025  # metres (Appendix)
    world_window: int = 100  # sliding window W, environment steps (not given in the paper: ours)
    world_decay: float = 0.98  # lambda in W_t = lambda W_{t-1} + w_t (Eq. 5; value is ours)
    pe_fourier_bands: int = 8  # Fourier bands of the 3D position fed to E_spatial
    pe_max_steps: int = 4096  # period scale of the sinusoidal step features fed to E_temporal

    # --- ego-working memory (Eq. 6-8) ------------------------------------------------------
    ego_queries: int = 4  # N intent queries (Appendix)
    ego_len: int = 16  # bank length L (Appendix ablation)
    ego_retrieval_layers: int = 2  # Eq. 8 (Appendix)
    world_retrieval_layers: int = 4  # Eq. 9 (Appendix)
    retrieval_heads: int = 4

    # --- action expert (Eq. 10-11) ---------------------------------------------------------
    chunk_len: int = 16  # k (Appendix)
    # actions of each chunk a client executes before it asks for the next (open loop; ServerInfo.execute_steps).
    # 0 = the whole chunk, as the paper runs (16 actions per 0.158 s inference: its 101.3 Hz).
    execute_steps: int = 0
    action_dim: int = 7  # 6-DoF end-effector delta + gripper
    dit_dim: int = 128
    dit_depth: int = 4
    dit_heads: int = 4
    dit_ffn_mult: float = 4.0
    train_timesteps: int = 100  # K of the forward process (cosine schedule)
    ddim_steps: int = 10  # Appendix
    # which ddim_steps of the K steps DDIM visits (scheduler.SPACINGS): "leading" 90, 80, ..., 0 starts short
    # of pure noise; "trailing" 99, 89, ..., 9 and "linspace" 99, 88, ..., 0 start at the last trained step.
    # Inference only (a checkpoint may be evaluated with another: `atlasvla eval --ddim-spacing`). Trailing: sampling
    # starts from pure noise, the forward marginal at K-1 only (docs/model.md; no measured difference on `tiny`).
    ddim_spacing: str = "trailing"
    cfg_scale: float = 1.5  # Appendix
    # Ours, inference only: the standard deviation of the initial DDIM noise x_K ~ N(0, noise_scale^2 I), a
    # sampling temperature. 1 = the paper's sampler (x_K ~ N(0, I)); below 1 the chunks stay nearer the model's
    # mean (`atlasvla eval --noise-scale`).
    noise_scale: float = 1.0
    cond_dropout: float = 0.1  # Appendix, each condition independently
    # Ours: with this probability BOTH conditions are replaced by the null ones together (then the
    # independent cond_dropout above applies to the rest): training for CFG's unconditional branch, which
    # independent dropout alone shows in cond_dropout^2 = 1 % of samples. 0: the paper's independent dropout only
    # (0.1 measured no better on `tiny`, docs/research-log.md).
    cfg_joint_dropout: float = 0.0
    depth_loss_weight: float = 0.1  # auxiliary loss of the learned depth head against sensor depth
    # Ours, not in the paper: an auxiliary regression of the NEXT SUBGOAL (where the end effector will
    # be at the demonstration's next gripper event, relative to now, base frame) from (C_ego, C_world).
    # Derived from ee_pose + actions alone (no privileged state), so any dataset has it. It gives the
    # conditioning a direct, noise-free signal for "where is the object", which the diffusion loss
    # alone teaches a from-scratch encoder only slowly. 0 = off (`paper`). Unused at inference.
    subgoal_loss_weight: float = 1.0
    subgoal_scale_m: float = 0.1  # metres per unit of the regressed subgoal offset
    # Ours: feed the predicted subgoal (detached, so only its own loss trains the head) into the action
    # denoiser as a global conditioning vector added to every action token, like the diffusion step
    # embedding. The DiT's cross-attention reads the subgoal from (C_ego, C_world) only slowly; this
    # hands it "where to go next" directly. Zero-initialised, so switching it on in a trained model
    # changes nothing until it trains; dropped together with the conditions (classifier-free
    # guidance's unconditional branch sees none). Needs subgoal_loss_weight > 0. Off in `paper`.
    subgoal_cond: bool = True
    # Ours: the subgoal after the demonstration's last gripper event is where the demonstration ends
    # (its final end-effector position) instead of none. A task whose last move has no gripper event
    # (return-to-start: grasp, then carry back to a pose that only memory holds) then still has a
    # target to regress, and the head (and the denoiser through subgoal_cond) is told where that move
    # goes. Training targets only (training.subgoal_targets).
    subgoal_final: bool = False

    # --- ablations (inference and training) ------------------------------------------------
    no_world: bool = False
    no_ego: bool = False
    no_world_update: bool = False
    no_spatial_pe: bool = False
    no_temporal_pe: bool = False
    no_world_cond: bool = False

    def __post_init__(self) -> None:
        _validate(self)

    # ---------------------------------------------------------------------------------------
    @property
    def executed_per_chunk(self) -> int:
        """Actions of each chunk executed before the next query: `execute_steps`, 0 meaning the whole chunk."""
        return self.execute_steps or self.chunk_len

    @property
    def tokens_per_frame(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    def ablations(self) -> list[str]:
        return [a for a in ABLATIONS if getattr(self, "no_" + a)]

    def with_ablations(self, names: list[str] | tuple[str, ...]) -> "AtlasConfig":
        unknown = [n for n in names if n not in ABLATIONS]
        if unknown:
            raise ConfigError(f"unknown ablation(s) {unknown}; choose from {list(ABLATIONS)}")
        return self.replace(**{"no_" + n: True for n in names})

    def replace(self, **changes: Any) -> "AtlasConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "AtlasConfig":
        if not isinstance(data, dict):
            raise ConfigError("config must be a JSON object")
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ConfigError(f"unknown config field(s): {unknown}")
        kwargs: dict[str, Any] = {}
        for k, v in data.items():
            expected = type(getattr(cls(), k))
            if expected is float and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if not isinstance(v, expected) or (expected is int and isinstance(v, bool)):
                raise ConfigError(f"config field {k!r} must be {expected.__name__}, got {type(v).__name__}")
            kwargs[k] = v
        return cls(**kwargs)


def backbone_tokens(c: AtlasConfig, text_tokens: int | None = None) -> int:
    """Tokens one backbone pass reads: text (max_text_tokens unless given), image, world, proprio, queries."""
    world = 0 if c.no_world else c.tokens_per_frame
    text = c.max_text_tokens if text_tokens is None else text_tokens
    return text + c.tokens_per_frame + world + int(c.use_proprio_token) + c.ego_queries


def _validate(c: AtlasConfig) -> None:
    def need(cond: bool, msg: str) -> None:
        if not cond:
            raise ConfigError(msg)

    need(
        c.image_size > 0 and c.patch_size > 0 and c.image_size % c.patch_size == 0,
        f"image_size ({c.image_size}) must be a positive multiple of patch_size ({c.patch_size})",
    )
    need(
        c.vision in ("vit", "openvla", "dinov2_siglip"),
        f"vision must be 'vit', 'openvla' or 'dinov2_siglip', got {c.vision!r}",
    )
    need(c.tokenizer in ("bytes", "llama"), f"tokenizer must be 'bytes' or 'llama', got {c.tokenizer!r}")
    need(c.prompt in ("raw", "openvla"), f"prompt must be 'raw' or 'openvla', got {c.prompt!r}")
    need(
        c.token_order in ("text_first", "openvla"),
        f"token_order must be 'text_first' or 'openvla', got {c.token_order!r}",
    )
    need(c.token_order == "text_first" or c.backbone == "llama2", "token_order 'openvla' needs backbone 'llama2'")
    need(c.backbone_norm_eps > 0.0, "backbone_norm_eps must be > 0")
    if c.openvla_weights:
        need(
            c.vision == "openvla" and c.backbone == "llama2",
            "openvla_weights needs vision 'openvla' and backbone 'llama2'",
        )
        need(
            not c.vision_weights and not c.backbone_weights,
            "openvla_weights holds the towers and the LLM: leave vision_weights and backbone_weights empty",
        )
    if c.backbone == "llama2":
        n = backbone_tokens(c)
        need(
            n <= LLAMA2_CONTEXT,
            f"the llama2 backbone reads {n} tokens (max_text_tokens {c.max_text_tokens} + image, world, proprio "
            f"and query tokens), more than its context of {LLAMA2_CONTEXT}",
        )
    need(c.backbone in ("transformer", "llama2"), f"backbone must be 'transformer' or 'llama2', got {c.backbone!r}")
    for name in ("vision_dim", "d_model", "dit_dim", "vision_depth", "backbone_depth", "dit_depth"):
        need(getattr(c, name) > 0, f"{name} must be > 0")
    for dim, heads in (
        ("vision_dim", "vision_heads"),
        ("d_model", "backbone_heads"),
        ("d_model", "retrieval_heads"),
        ("dit_dim", "dit_heads"),
    ):
        need(
            getattr(c, heads) > 0 and getattr(c, dim) % getattr(c, heads) == 0,
            f"{dim} ({getattr(c, dim)}) must be divisible by {heads} ({getattr(c, heads)})",
        )
    need(
        c.world_capacity >= c.tokens_per_frame,
        f"world_capacity ({c.world_capacity}) must hold at least one frame ({c.tokens_per_frame} tokens)",
    )
    need(c.voxel_size > 0, "voxel_size must be > 0 metres")
    need(c.world_window >= 1, "world_window must be >= 1 step")
    need(0.0 < c.world_decay <= 1.0, "world_decay (lambda) must be in (0, 1]")
    need(c.ego_queries >= 1 and c.ego_len >= 2, "need ego_queries >= 1 and ego_len >= 2")
    need(c.chunk_len >= 1 and c.action_dim == 7, "chunk_len >= 1 and action_dim == 7 (6-DoF + gripper)")
    need(0 <= c.execute_steps <= c.chunk_len, f"execute_steps must be in 0..chunk_len ({c.chunk_len}; 0 = all)")
    need(c.ddim_steps >= 1 and c.train_timesteps >= c.ddim_steps, "need 1 <= ddim_steps <= train_timesteps")
    need(c.cfg_scale >= 0.0, "cfg_scale must be >= 0")
    need(0.0 <= c.noise_scale <= 4.0, "noise_scale (std of the initial DDIM noise) must be in [0, 4]")
    need(0.0 <= c.cond_dropout < 1.0, "cond_dropout must be in [0, 1)")
    need(0.0 <= c.cfg_joint_dropout < 1.0, "cfg_joint_dropout must be in [0, 1)")
    need(c.ddim_spacing in SPACINGS, f"ddim_spacing must be one of {list(SPACINGS)}, got {c.ddim_spacing!r}")
    need(c.depth_scale_m >= 0.0, "depth_scale_m must be >= 0 metres (0 = none)")
    need(c.depth_conf_loss_weight >= 0.0, "depth_conf_loss_weight must be >= 0")
    need(c.depth_loss_weight >= 0.0 and c.subgoal_loss_weight >= 0.0, "loss weights must be >= 0")
    need(c.keypoints >= 0, "keypoints must be >= 0")
    need(
        c.keypoint_stride >= 1 and c.patch_size % c.keypoint_stride == 0,
        f"keypoint_stride ({c.keypoint_stride}) must divide patch_size ({c.patch_size})",
    )
    need(c.subgoal_scale_m > 0.0, "subgoal_scale_m must be > 0 metres")
    need(
        not c.subgoal_cond or c.subgoal_loss_weight > 0.0,
        "subgoal_cond needs subgoal_loss_weight > 0 (the subgoal head it reads is trained by that loss)",
    )
    need(0.0 < c.depth_min_m < c.depth_max_m, "need 0 < depth_min_m < depth_max_m")
    need(c.max_text_tokens >= 2 and c.vocab_size >= 259, "max_text_tokens >= 2 and vocab_size >= 259")


def _tiny() -> AtlasConfig:
    return AtlasConfig(preset="tiny")


def _paper() -> AtlasConfig:
    # OpenVLA-7B's DINOv2 + SigLIP towers at 224 with patch 14 -> 16 x 16 = 256 patches, its projector and
    # LLaMA-2 7B backbone with its tokenizer and prompt (openvla_weights: the published folder); a DiT of ~300M
    # parameters (d=1024, 14 blocks of self + ego + world attention + FFN). The paper's losses and conditioning
    # only: no keypoint stem, no subgoal head or subgoal condition. The text may use what the LLM's context
    # leaves after the image, world, proprio and query tokens (2048 - 256 - 256 - 1 - 4 = 1531).
    return AtlasConfig(
        preset="paper",
        image_size=224,
        patch_size=14,
        vision="openvla",
        vision_dim=2176,
        vision_depth=24,
        vision_heads=16,
        backbone="llama2",
        d_model=4096,
        backbone_depth=32,
        backbone_heads=32,
        backbone_ffn_mult=11008 / 4096,
        vocab_size=32064,
        max_text_tokens=LLAMA2_CONTEXT - 2 * 256 - 1 - 4,
        tokenizer="llama",
        prompt="openvla",
        token_order="openvla",
        backbone_norm_eps=1e-6,
        retrieval_heads=32,
        dit_dim=1024,
        dit_depth=14,
        dit_heads=16,
        world_capacity=2048,
        keypoints=0,
        subgoal_loss_weight=0.0,
        subgoal_cond=False,
    )


PRESETS = {"tiny": _tiny, "paper": _paper}


def get_preset(name: str, **overrides: Any) -> AtlasConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    cfg = PRESETS[name]()
    return cfg.replace(**overrides) if overrides else cfg
