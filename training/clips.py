"""Teacher-forced training through episode clips, on the same code path as inference.

A clip starts at an episode's first frame (the anchored frame) and runs T steps; memory state is
carried from step to step exactly as the policy does online (`AtlasVLA.observe`), and the diffusion
loss of every step's action chunk is averaged. Long clips may be cut into truncated-BPTT segments:
the memory carries on, detached, from one segment to the next.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, TypedDict

import numpy as np
import torch

from atlasvla.model.config import AtlasConfig
from atlasvla.model.network import AtlasVLA, MemoryState, StepBatch
from atlasvla.model.normalize import ActionStats
from atlasvla.model.preprocess import intrinsics_matrix, preprocess_frames
from atlasvla.model.tokenizer import tokenizer_for


@dataclass
class EpisodeArrays:
    """One demonstration, as recorded (any frame size)."""

    rgb: np.ndarray  # uint8 [T, H, W, 3]
    depth: np.ndarray | None  # float32 [T, H, W] metres, or None
    ee_pose: np.ndarray  # float [T, 4, 4] base frame
    gripper: np.ndarray  # float [T] in [0, 1]
    actions: np.ndarray  # float [T, 7] DELTA_EE + gripper command
    intrinsics: tuple[float, float, float, float, int, int]  # fx, fy, cx, cy, width, height
    hand_to_camera: np.ndarray  # [4, 4]
    instruction: str
    action_chunks: np.ndarray | None = None  # float [T, K, 7] target chunks when recorded (dataset schema)


class PreparedEpisode(TypedDict):
    """One episode at model resolution S (`prepare_episode`), ready for `collate_clips`."""

    rgb: np.ndarray  # uint8 [T, 3, S, S]
    depth: np.ndarray | None  # float32 [T, S, S] metres, 0 = missing; None = no sensor depth
    K: np.ndarray  # float32 [3, 3] intrinsics at S
    hand_to_camera: np.ndarray  # float32 [4, 4]
    ee_pose: np.ndarray  # float32 [T, 4, 4] base frame
    gripper: np.ndarray  # float32 [T]
    targets: np.ndarray  # float32 [T, chunk, 7] normalised action chunks
    subgoal: np.ndarray  # float32 [T, 4] next-subgoal offset + valid flag (subgoal_targets)
    instruction: str


@dataclass
class ClipBatch:
    """B clips x T steps at model resolution S (tensors, ready for `clip_loss`)."""

    image: torch.Tensor  # uint8 [B, T, 3, S, S]
    depth: torch.Tensor  # float [B, T, S, S]
    has_depth: torch.Tensor  # bool [B]
    K: torch.Tensor  # float [B, 3, 3] at S
    hand_to_camera: torch.Tensor  # [B, 4, 4]
    ee_pose: torch.Tensor  # [B, T, 4, 4]
    gripper: torch.Tensor  # [B, T]
    targets: torch.Tensor  # float [B, T, chunk, 7] normalised action chunks
    active: torch.Tensor  # bool [B, T] step exists in that episode
    text_ids: torch.Tensor
    text_mask: torch.Tensor
    subgoal: torch.Tensor  # float [B, T, 4] next-subgoal offset + valid flag (subgoal_targets)

    def step_batch(self, t: int, device: torch.device, step: int) -> StepBatch:
        """Step t of every clip as the model's input, labelled environment step `step`."""
        B = self.image.shape[0]
        return StepBatch(
            image=self.image[:, t].to(device).float() / 255.0,
            depth=self.depth[:, t].to(device),
            has_depth=self.has_depth.to(device),
            K=self.K.to(device),
            hand_to_camera=self.hand_to_camera.to(device),
            ee_pose=self.ee_pose[:, t].to(device),
            gripper=self.gripper[:, t].to(device),
            step=torch.full((B,), step, dtype=torch.long, device=device),
            text_ids=self.text_ids.to(device),
            text_mask=self.text_mask.to(device),
        )


def chunk_targets(actions: np.ndarray, chunk: int) -> np.ndarray:
    """[T, 7] -> [T, chunk, 7]: chunk at t = actions[t : t+chunk]; past the end, hold still
    (zero pose delta) with the last gripper command."""
    T = actions.shape[0]
    pad = np.zeros((chunk, 7), actions.dtype)
    pad[:, 6] = actions[-1, 6]
    ext = np.concatenate([actions, pad])
    idx = np.arange(T)[:, None] + np.arange(chunk)[None]
    return ext[idx]


def episode_chunks(ep: EpisodeArrays, chunk: int) -> np.ndarray:
    """[T, chunk, 7] target chunks: the recorded `action_chunks` when the episode has them (cut to
    `chunk`, or held still past their end with their last gripper command), else
    `chunk_targets(actions)`."""
    if ep.action_chunks is None:
        return chunk_targets(np.asarray(ep.actions, np.float32), chunk)
    c = np.asarray(ep.action_chunks, np.float32)
    if c.shape[1] >= chunk:
        return c[:, :chunk].copy()
    pad = np.zeros((c.shape[0], chunk - c.shape[1], 7), np.float32)
    pad[..., 6] = c[:, -1:, 6]
    return np.concatenate([c, pad], axis=1)


def param_groups(model: AtlasVLA, keypoint_lr_mult: float, goal_lr_mult: float = 1.0) -> list[dict[str, Any]]:
    """AdamW parameter groups (key "lr_mult": the multiple of the base LR):
    the keypoint stem (config.keypoints) at `keypoint_lr_mult`: a few thousand conv weights behind a
    softmax over every cell of the frame, slow to move at the base LR;
    the denoiser's subgoal-condition MLP (config.subgoal_cond) at `goal_lr_mult`: zero-initialised, so
    when it is added to a trained DiT it must grow from nothing within a fine-tune's few steps;
    everything else at 1x."""
    groups: dict[str, list[torch.nn.Parameter]] = {"rest": [], "kp": [], "goal": []}
    for n, p in model.named_parameters():
        groups["kp" if n.startswith("keypoints.") else "goal" if n.startswith("denoiser.goal.") else "rest"].append(p)
    mult = {"rest": 1.0, "kp": keypoint_lr_mult, "goal": goal_lr_mult}
    return [{"params": ps, "lr_mult": mult[k]} for k, ps in groups.items() if ps or k == "rest"]


def subgoal_targets(ee_pose: np.ndarray, actions: np.ndarray, scale_m: float, final: bool = False) -> np.ndarray:
    """Next subgoal of every step, from the demonstration alone (config.subgoal_loss_weight).

    The subgoal of step t is where the end effector is at the next gripper event after t (the
    first step of a new gripper command: the grasp, then the release). ee_pose [T, 4, 4], actions
    [T, 7] -> [T, 4]: (p_event - p_t) / scale_m in the base frame, and 1 where such an event
    exists (0 after the last one: nothing left to regress). With `final` (config.subgoal_final)
    the demonstration's last step T-1 is one more event, so the steps after the last gripper event
    regress where the demonstration ends (only the last step itself has none)."""
    T = actions.shape[0]
    closed = actions[:, 6] > 0.5
    events = np.nonzero(closed[1:] != closed[:-1])[0] + 1  # [E] ascending
    if final and T > 1 and (len(events) == 0 or events[-1] < T - 1):
        events = np.append(events, T - 1)
    out = np.zeros((T, 4), np.float32)
    nxt = np.searchsorted(events, np.arange(T), side="right")  # index of the first event > t
    has = nxt < len(events)
    pos = ee_pose[:, :3, 3]
    out[has, :3] = (pos[events[nxt[has]]] - pos[has]) / scale_m
    out[has, 3] = 1.0
    return out


def prepare_episode(ep: EpisodeArrays, cfg: AtlasConfig, stats: ActionStats) -> PreparedEpisode:
    """Frames to the model resolution once (`preprocess_frames`, the function serving uses), the
    action chunks normalised, and the subgoal targets."""
    fx, fy, cx, cy, _, _ = ep.intrinsics
    f = preprocess_frames(ep.rgb, ep.depth, intrinsics_matrix(fx, fy, cx, cy), cfg.image_size)
    return {
        "rgb": f.rgb.transpose(0, 3, 1, 2).copy(),
        "depth": f.depth,
        "K": f.K.astype(np.float32),
        "hand_to_camera": np.asarray(ep.hand_to_camera, np.float32),
        "ee_pose": np.asarray(ep.ee_pose, np.float32),
        "gripper": np.asarray(ep.gripper, np.float32),
        "targets": stats.normalize(episode_chunks(ep, cfg.chunk_len)),
        "subgoal": subgoal_targets(
            np.asarray(ep.ee_pose, np.float64), np.asarray(ep.actions), cfg.subgoal_scale_m, final=cfg.subgoal_final
        ),
        "instruction": ep.instruction,
    }


def collate_clips(prepared: list[PreparedEpisode], T: int, cfg: AtlasConfig, start: int = 0) -> ClipBatch:
    """Clips of T steps starting at step `start` (0 = the first, anchored frame)."""
    B = len(prepared)
    S = cfg.image_size
    img = torch.zeros(B, T, 3, S, S, dtype=torch.uint8)
    depth = torch.zeros(B, T, S, S)
    pose = torch.eye(4).repeat(B, T, 1, 1)
    grip = torch.zeros(B, T)
    tgt = torch.zeros(B, T, cfg.chunk_len, 7)
    sub = torch.zeros(B, T, 4)
    active = torch.zeros(B, T, dtype=torch.bool)
    has = torch.zeros(B, dtype=torch.bool)
    for i, p in enumerate(prepared):
        n = max(0, min(T, p["rgb"].shape[0] - start))
        sl = slice(start, start + n)
        img[i, :n] = torch.from_numpy(p["rgb"][sl])
        if p["depth"] is not None:
            depth[i, :n] = torch.from_numpy(p["depth"][sl])
            has[i] = True
        pose[i, :n] = torch.from_numpy(p["ee_pose"][sl])
        grip[i, :n] = torch.from_numpy(p["gripper"][sl])
        tgt[i, :n] = torch.from_numpy(p["targets"][sl])
        if "subgoal" in p:
            sub[i, :n] = torch.from_numpy(p["subgoal"][sl])
        active[i, :n] = True
    ids, mask = tokenizer_for(cfg).batch([p["instruction"] for p in prepared], cfg.max_text_tokens)
    return ClipBatch(
        img,
        depth,
        has,
        torch.from_numpy(np.stack([p["K"] for p in prepared])),
        torch.from_numpy(np.stack([p["hand_to_camera"] for p in prepared])),
        pose,
        grip,
        tgt,
        active,
        ids,
        mask,
        sub,
    )


def clip_loss(
    model: AtlasVLA,
    clip: ClipBatch,
    generator: torch.Generator | None = None,
    tbptt: int | None = None,
    backward: bool = False,
    step_offset: int = 0,
    memory: MemoryState | None = None,
    loss_steps: set[int] | None = None,
    net: torch.nn.Module | None = None,
    repeats: int = 1,
) -> tuple[float, dict[str, float], MemoryState]:
    """Run the clip step by step with carried memory. Returns (mean loss, parts, final memory).

    With backward=True, gradients are accumulated segment by segment (truncated BPTT every `tbptt`
    steps, memory detached between segments) so a long clip fits in memory.

    loss_steps: if given, only those steps carry a loss; every other step still updates the memories
    (exactly as online) but runs without autograd, and each loss step starts from detached memory.
    This is truncated BPTT of length 1 at a fraction of the cost, used by `atlasvla train`.

    repeats: noise draws per observation in the diffusion loss (`AtlasVLA.diffusion_loss`).
    net: the module to call for loss steps (e.g. the DistributedDataParallel wrapper of `model`);
    gradients are synchronised only on the last backward of the clip (no_sync before it).
    """
    net = model if net is None else net
    last_loss_step = max(loss_steps) if loss_steps else None
    cfg = model.cfg
    dev = next(model.parameters()).device
    B, T = clip.active.shape
    mem = model.empty_memory(B, dev) if memory is None else memory
    seg = tbptt or T
    total, parts_sum, n_steps = 0.0, {"diffusion": 0.0, "depth": 0.0, "subgoal": 0.0}, 0
    weights = {
        "diffusion": 1.0,
        "depth": cfg.depth_loss_weight,
        "subgoal": cfg.subgoal_loss_weight,
        "depth_conf": cfg.depth_conf_loss_weight,
    }
    n_active: float
    if loss_steps is not None:
        n_active = sum(int(clip.active[:, t].sum()) for t in loss_steps if t < T) or 1
        seg = 1
    else:
        n_active = clip.active.sum().clamp_min(1).item()
    per_step_backward = loss_steps is not None and backward
    no_sync = getattr(net, "no_sync", None)  # DistributedDataParallel's
    for s0 in range(0, T, seg):
        seg_loss = torch.zeros((), device=dev)
        for t in range(s0, min(T, s0 + seg)):
            act = clip.active[:, t].to(dev)
            if not act.any():
                continue
            b = clip.step_batch(t, dev, t + step_offset)
            if loss_steps is not None and t not in loss_steps:
                with torch.no_grad():
                    _, mem, _ = model.observe(mem, b, active=act)
                continue
            sync = loss_steps is None or t == last_loss_step or no_sync is None
            sub = clip.subgoal[:, t].to(dev)
            with contextlib.nullcontext() if sync or no_sync is None else no_sync():
                losses, mem = net(mem, b, act, clip.targets[:, t].to(dev), generator, repeats, sub)
                frac = int(act.sum()) / n_active
                step_loss = sum(weights[k] * v for k, v in losses.items()) * frac
                if per_step_backward:
                    step_loss.backward()
            seg_loss = seg_loss + (step_loss.detach() if per_step_backward else step_loss)
            for k, v in losses.items():
                parts_sum[k] = parts_sum.get(k, 0.0) + v.item() * frac
            n_steps += 1
        if backward and seg_loss.requires_grad:
            seg_loss.backward()
        total += seg_loss.item()
        mem = mem.detach() if backward else mem
    return total, parts_sum, mem


@torch.no_grad()
def conditioning_probe(
    model: AtlasVLA,
    prepared: list[PreparedEpisode],
    stats: ActionStats,
    n: int = 16,
    horizon: int = 8,
    seed: int = 0,
) -> dict[str, float]:
    """Does the first chunk depend on the first frame? (a cheap training-time diagnostic)

    For n demonstrations, observe only the anchored first frame, sample the first chunk (DDIM + CFG,
    fixed noise) and compare the mean of its first `horizon` translations with the demonstration's.
    A policy that ignores the image predicts the same chunk for every layout (pred_std ~ 0) and
    its error equals the demos' spread around their mean. Returns per-axis (x, y) standard deviations
    across layouts, the Pearson correlation with the demos, and the mean absolute error in metres; with a
    subgoal head also the xy error of the first predicted subgoal (the grasp) and that of a constant guess.
    """
    was_training = model.training
    model.eval()
    try:
        eps = prepared[:n]
        cfg = model.cfg
        dev = next(model.parameters()).device
        clip = collate_clips(eps, 1, cfg)
        B = len(eps)
        b = clip.step_batch(0, dev, 0)
        cond, _, _ = model.observe(model.empty_memory(B, dev), b)
        g = torch.Generator().manual_seed(seed)
        noise = torch.randn(1, cfg.chunk_len, cfg.action_dim, generator=g).expand(B, -1, -1).to(dev)  # same for all
        pred = stats.unnormalize(model.sample(cond, noise).cpu().numpy())[:, :horizon, :3].mean(1)  # [B, 3]
        demo = stats.unnormalize(clip.targets[:, 0].numpy())[:, :horizon, :3].mean(1)
        sub = None
        if model.subgoal_head is not None:
            scale = cfg.subgoal_scale_m
            sub = (model.predict_subgoal(cond).cpu().numpy()[:, :2] * scale, clip.subgoal[:, 0, :2].numpy() * scale)
    finally:
        model.train(was_training)
    out: dict[str, float] = {}
    for i, ax in enumerate("xy"):
        p, d = pred[:, i], demo[:, i]
        out[f"pred_std_{ax}"] = float(p.std())
        out[f"demo_std_{ax}"] = float(d.std())
        out[f"corr_{ax}"] = float(np.corrcoef(p, d)[0, 1]) if p.std() > 0 and d.std() > 0 else 0.0
    out["abs_err_m"] = float(np.abs(pred[:, :2] - demo[:, :2]).mean())
    if sub is not None:  # where the first subgoal (the grasp) is, read from the first frame's conditioning
        sp, st = sub
        out["subgoal_err_m"] = float(np.abs(sp - st).mean())
        out["subgoal_spread_m"] = float(np.abs(st - st.mean(0)).mean())  # the error of a constant guess
    return out
