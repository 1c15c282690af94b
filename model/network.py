"""The AtlasVLA network: one observation step (Eq. 2-9) and the conditioned denoiser (Eq. 10-11).

Per-episode state (`MemoryState`) is explicit data passed in and returned, never a module attribute,
so B episodes at different steps run as one batch and the same code path trains (teacher forcing
through a clip that starts at the episode's first frame) and infers.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from . import loading
from .backbone import build_backbone
from .config import AtlasConfig
from .dit import ActionDenoiser, DenoiserContext
from .ego_memory import EgoBank, consolidate, empty_ego_bank
from .encoders import DepthHead, SpatialKeypoints3D, build_vis_proj, build_vision, depth_confidence_loss
from .geometry import back_project, camera_extrinsics, patch_centres, patch_depth, sensor_confidence
from .layers import Linear, fourier3d, sinusoidal, zero_init_mlp
from .retrieval import MemoryRetrieval
from .scheduler import DDIMScheduler
from .world_memory import WorldMemory, empty_world_memory, update_world_memory


@dataclass
class MemoryState:
    world: WorldMemory  # persistent world state memory M_t
    ego: EgoBank  # ego-working memory bank M_ego_t

    def detach(self) -> "MemoryState":
        return MemoryState(self.world.detach(), self.ego.detach())

    def select(self, idx: torch.Tensor | slice) -> "MemoryState":
        return MemoryState(self.world.select(idx), self.ego.select(idx))

    @staticmethod
    def cat(items: list["MemoryState"]) -> "MemoryState":
        return MemoryState(WorldMemory.cat([m.world for m in items]), EgoBank.cat([m.ego for m in items]))


@dataclass
class StepBatch:
    """One observation per episode, already at model resolution S (preprocess.py, batched by policy.preprocess)."""

    image: torch.Tensor  # float [B, 3, S, S] in [0, 1], RGB
    depth: torch.Tensor  # float [B, S, S] metres along the optical axis (0 where missing / not sent)
    has_depth: torch.Tensor  # bool [B]  sensor depth was sent (else the learned depth head is used)
    K: torch.Tensor  # float [B, 3, 3] intrinsics at resolution S
    hand_to_camera: torch.Tensor  # float [B, 4, 4] T_h2e
    ee_pose: torch.Tensor  # float [B, 4, 4] psi(S_t), base frame
    gripper: torch.Tensor  # float [B] in [0, 1]
    step: torch.Tensor  # int64 [B] environment step t
    text_ids: torch.Tensor  # int64 [B, Lt]
    text_mask: torch.Tensor  # bool [B, Lt]


@dataclass
class Conditions:
    ego: torch.Tensor  # C_ego   [B, N, d]
    world: torch.Tensor  # C_world [B, N, d]


@dataclass
class Percept:
    """What a step computes from the observation alone (`AtlasVLA.perceive`), before either memory."""

    m_hat: torch.Tensor  # m_hat_t [B, P, d] tokens with 3D and time embeddings (Eq. 3)
    pts: torch.Tensor  # P_t [B, P, 3] patch positions, base frame, metres (Eq. 2)
    pconf: torch.Tensor  # c_t [B, P] patch depth confidence
    e_t: torch.Tensor  # E_temporal(t) [B, d]
    z_ego: torch.Tensor  # Z_ego [B, N, d] the intent queries after the backbone (Eq. 6)
    kp_cond: torch.Tensor | None  # [B, N, d] keypoint term added to C_ego (config.keypoints), or None
    aux: dict[str, torch.Tensor]  # auxiliary training losses (depth head)


Retrieval = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]  # (queries, memory, valid) -> out


@dataclass(frozen=True)
class StepParts:
    """The compute parts a step runs, in the paper's order: perception (Eq. 2-3, 6: the observation alone), the
    ego and world retrievals (Eq. 8-9) and the action chunk (Eq. 10-11: DDIM + CFG over the denoiser). The
    network's own are `AtlasVLA.step_parts()`; a runtime gives others of the same signatures (onnx_runtime.py:
    exported graphs in ONNX Runtime) while the maths between them (both memory updates) stays the network's."""

    perceive: Callable[[StepBatch], Percept]
    ego_retrieval: Retrieval
    world_retrieval: Retrieval
    sample: Callable[[Conditions, torch.Tensor], torch.Tensor]  # (conditions, noise [B, T, A]) -> actions


# Stored and run in AtlasVLA.compute_dtype (bfloat16 when served so): the vision towers, the projector, the LLM,
# both retrievals and the DiT. The rest (depth head, position / time / proprio embeddings, queries and null
# conditions, keypoint stem, subgoal head) is small and stays float32, as do all buffers and both memories.
COMPUTE_MODULES: tuple[str, ...] = ("vision", "vis_proj", "backbone", "ego_retrieval", "world_retrieval", "denoiser")


def cast_parameters(module: nn.Module, dtype: torch.dtype) -> None:
    """Replace each floating parameter of `module` by its cast to `dtype`, one at a time (the old one is freed
    before the next is made), leaving buffers as they are. Meta parameters stay meta, in the new dtype."""
    for m in module.modules():
        for name, p in list(m._parameters.items()):
            if p is not None and p.is_floating_point() and p.dtype != dtype:
                m._parameters[name] = nn.Parameter(p.detach().to(dtype), requires_grad=p.requires_grad)


class AtlasVLA(nn.Module):
    """The whole network; `observe` is one observation step, `sample` the action chunk (DDIM + CFG)."""

    uv: torch.Tensor  # buffer [P, 2]: pixel centres of the patches
    vision: nn.Module
    # The precision of the COMPUTE_MODULES' weights and arithmetic (`set_compute_dtype`): float32, or bfloat16
    # with one copy of their weights in bfloat16; everything else stays float32 (docs/model.md, "Precision").
    compute_dtype: torch.dtype = torch.float32

    def __init__(self, cfg: AtlasConfig, pretrained: bool = True, dtype: torch.dtype = torch.float32) -> None:
        """pretrained: load `cfg.openvla_weights` now (float32, on the CPU); False leaves OpenVLA's parts on the
        meta device for `loading.build_network` to load in the served dtype and device.
        dtype: the dtype our own compute modules (retrievals, DiT) are made and initialised in (float32 for
        training; `loading.build_network` passes the served one, so that no float32 copy of them is made)."""
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model

        @contextlib.contextmanager
        def from_files() -> Iterator[None]:  # OpenVLA's parts: their weights come from files, made in dtype
            with loading.default_dtype(dtype):
                if cfg.openvla_weights:
                    with loading.parameters_on_meta():
                        yield
                else:
                    yield

        with from_files():
            if cfg.vision_weights:  # paper: pretrained, frozen
                from .hf_adapters import AdapterError, PretrainedDualVision

                self.vision = PretrainedDualVision(cfg.vision_weights)
                if self.vision.out_dim != cfg.vision_dim:
                    raise AdapterError(f"vision_dim is {cfg.vision_dim} but the weights give {self.vision.out_dim}")
            else:
                self.vision = build_vision(cfg)
            self.vis_proj = build_vis_proj(cfg)  # X_t -> m_t features
        self.depth_head = DepthHead(
            cfg.vision_dim, cfg.grid, confidence="error" if cfg.depth_conf_loss_weight > 0 else "sigmoid"
        )
        self.depth_estimator = None
        if cfg.depth_weights:
            from .hf_adapters import PretrainedDepth

            self.depth_estimator = PretrainedDepth(cfg.depth_weights, scale_m=cfg.depth_scale_m)
        pe_in = 3 + 6 * cfg.pe_fourier_bands
        self.e_spatial = nn.Sequential(Linear(pe_in, d), nn.GELU(), Linear(d, d))  # E_spatial (MLP)
        self.e_temporal = nn.Sequential(Linear(d, d), nn.GELU(), Linear(d, d))  # E_temporal (MLP)
        self.proprio = nn.Sequential(Linear(10, d), nn.GELU(), Linear(d, d))
        with from_files():
            self.backbone = build_backbone(cfg)
        if cfg.backbone_weights:
            from .backbone import load_llama_weights

            load_llama_weights(self.backbone, cfg.backbone_weights)
        if cfg.openvla_weights and pretrained:  # towers, projector (vis_proj) and LLM from OpenVLA's release
            from .openvla import load_openvla_weights

            load_openvla_weights(self, cfg.openvla_weights)
        self.keypoints = None  # ours (config.py)
        if cfg.keypoints > 0:
            self.keypoints = SpatialKeypoints3D(cfg.keypoints, cfg.image_size, cfg.keypoint_stride)
            # zero-initialised: adding the stem to a trained model leaves it unchanged
            self.kp_to_queries = zero_init_mlp(3 * cfg.keypoints, d, cfg.ego_queries * d, nn.GELU())
            self.kp_to_cond = zero_init_mlp(3 * cfg.keypoints, d, cfg.ego_queries * d, nn.GELU())
        self.q_ego = nn.Parameter(torch.randn(cfg.ego_queries, d) * 0.02)  # Q_ego [N, d]
        with loading.default_dtype(dtype):  # our own compute modules, made and initialised in it
            self.ego_retrieval = MemoryRetrieval(d, cfg.retrieval_heads, cfg.ego_retrieval_layers)  # Eq. 8
            self.world_retrieval = MemoryRetrieval(d, cfg.retrieval_heads, cfg.world_retrieval_layers)  # Eq. 9
        self.null_ego = nn.Parameter(torch.randn(cfg.ego_queries, d) * 0.02)  # learned null conditions
        self.null_world = nn.Parameter(torch.randn(cfg.ego_queries, d) * 0.02)
        with loading.default_dtype(dtype):
            self.denoiser = ActionDenoiser(
                cfg.action_dim,
                cfg.chunk_len,
                d,
                cfg.dit_dim,
                cfg.dit_depth,
                cfg.dit_heads,
                cfg.dit_ffn_mult,
                world_cond=not cfg.no_world_cond,
                goal_dim=3 if cfg.subgoal_cond else 0,
            )
        self.scheduler = DDIMScheduler(cfg.train_timesteps)
        self.subgoal_head = None  # ours (config.py): aux only
        if cfg.subgoal_loss_weight > 0:
            n_in = 2 * cfg.ego_queries * d
            self.subgoal_head = nn.Sequential(nn.LayerNorm(n_in), Linear(n_in, d), nn.GELU(), Linear(d, 3))
        self.register_buffer("uv", patch_centres(cfg.grid, cfg.patch_size), persistent=False)

    # ---- precision -----------------------------------------------------------------------------
    def set_compute_dtype(self, dtype: torch.dtype) -> "AtlasVLA":
        """Store and run the COMPUTE_MODULES' parameters in `dtype` (one copy: each parameter is replaced by
        its cast); buffers (patch centres, pixel normalisation) and every other module stay float32, and so do
        camera geometry, back-projection and both memories' state and updates. float32 -> bfloat16 rounds the
        weights: going back to float32 does not restore the bits."""
        for name in COMPUTE_MODULES:
            cast_parameters(getattr(self, name), dtype)
        self.compute_dtype = dtype
        return self

    def compile_denoiser(self, mode: str | None = None, backend: str = "inductor") -> None:
        """Run the DiT's per-DDIM-step call (`ActionDenoiser.denoise`, ddim_steps x 2 rows per chunk with
        guidance) through torch.compile (inductor). On CUDA the default `mode` is "reduce-overhead" (CUDA graphs):
        each call then starts a new graph step and returns a copy, so no graph-owned output outlives the next
        call. The same function as the eager one (tests/model/test_compile.py); the first chunk of each batch
        size pays the compilation."""
        den = self.denoiser
        if not isinstance(den, ActionDenoiser):
            raise TypeError(f"only the torch denoiser compiles, not {type(den).__name__}")
        cuda = den.pos.device.type == "cuda"
        if backend == "inductor":
            mode = mode or ("reduce-overhead" if cuda else None)
        compiled = torch.compile(den.denoise, backend=backend, mode=mode, dynamic=False)

        def denoise(a_k: torch.Tensor, t_emb: torch.Tensor, ctx: DenoiserContext) -> torch.Tensor:
            if cuda:
                torch.compiler.cudagraph_mark_step_begin()
                return compiled(a_k, t_emb, ctx).clone()
            return compiled(a_k, t_emb, ctx)

        object.__setattr__(den, "denoise", denoise)

    # ---- state -------------------------------------------------------------------------------
    def empty_memory(self, batch: int, device: torch.device | str = "cpu") -> MemoryState:
        c = self.cfg
        return MemoryState(
            world=empty_world_memory(batch, c.world_capacity, c.d_model, device=device),
            ego=empty_ego_bank(batch, c.ego_len, c.ego_queries, c.d_model, device=device),
        )

    def temporal(self, step: torch.Tensor) -> torch.Tensor:
        """E_temporal(t): step [B] -> [B, d]; zero under the w/o temporal PE ablation."""
        e = self.e_temporal(sinusoidal(step.float(), self.cfg.d_model, float(self.cfg.pe_max_steps)))
        return e * 0.0 if self.cfg.no_temporal_pe else e

    # ---- one observation step: Eq. 2-9 ------------------------------------------------------------
    def observe(
        self,
        mem: MemoryState,
        b: StepBatch,
        active: torch.Tensor | None = None,
        need: torch.Tensor | None = None,
        parts: StepParts | None = None,
    ) -> tuple[Conditions, MemoryState, dict[str, torch.Tensor]]:
        """Eq. 2-9 for one observation per episode: both memories updated for all B episodes, the conditions
        (C_ego, C_world) retrieved for the episodes in `need` (bool [B]; None = all), in their order: the
        retrievals (Eq. 8-9) only feed the action expert, so a memory-only step skips them. `parts`: the
        perception and retrievals to run (default `step_parts()`, this network's own).
        Returns (conditions [n, N, d] each, the new memory, auxiliary training losses)."""
        c = self.cfg
        parts = self.step_parts() if parts is None else parts
        p = parts.perceive(b)
        z_ego, e_t, kp_cond = p.z_ego, p.e_t, p.kp_cond
        world = mem.world
        if not c.no_world:  # Eq. 4-5
            world = update_world_memory(
                world,
                p.m_hat,
                p.pts,
                p.pconf,
                b.step,
                voxel_size=c.voxel_size,
                decay=c.world_decay,
                window=c.world_window,
                naive=c.no_world_update,
                active=active,
            )
        aux = p.aux  # the depth head's training losses
        entry = z_ego + e_t[:, None, :]
        ego = mem.ego if c.no_ego else consolidate(mem.ego, entry, b.step, active)  # Eq. 7
        new_mem = MemoryState(world, ego)
        if need is None or bool(need.all()):
            return self._retrieve(parts, z_ego, entry, ego, world.feat, world.occupied(), kp_cond), new_mem, aux
        if not bool(need.any()):  # a memory-only step: no conditions
            return Conditions(z_ego[:0], z_ego[:0]), new_mem, aux
        idx = need.nonzero()[:, 0]
        cond = self._retrieve(
            parts,
            z_ego[idx],
            entry[idx],
            ego.select(idx),
            world.feat[idx],
            world.occupied()[idx],
            None if kp_cond is None else kp_cond[idx],
        )
        return cond, new_mem, aux

    def perceive(
        self,
        b: StepBatch,
        estimate: bool = False,
        vision: Callable[[torch.Tensor], torch.Tensor] | None = None,
        backbone: Callable[..., torch.Tensor] | None = None,
    ) -> Percept:
        """Everything of a step that reads only the observation, not the memories: the patch tokens and
        their 3D positions (Eq. 2-3), the keypoint stem, and the backbone's Z_ego (Eq. 6).
        estimate: run the depth estimator even when every episode sent depth (its values are then unused:
        the ONNX export traces this form, so one graph serves batches with and without sensor depth).
        vision, backbone: stand-ins of the same signatures for the encoder and the backbone (default this
        network's own: a runtime's, onnx_runtime.py)."""
        c = self.cfg
        B = b.image.shape[0]
        vision = self.vision if vision is None else vision
        backbone = self.backbone if backbone is None else backbone
        dt = self.compute_dtype  # the COMPUTE_MODULES' inputs are cast to it, their outputs back to float32
        X = vision(b.image).float()  # X_t [B, P, Dv] (the encoder normalises pixels in float32, then casts)
        m = self.vis_proj(X.to(dt)).float()  # m_t features [B, P, d]

        # depth D_t and confidence c_t per patch: sensor if sent, else the estimator. At inference the
        # estimator only runs when some episode sent no depth (training always runs it for its aux loss).
        all_sensor = not estimate and bool(b.has_depth.all())
        conf_px = sensor_confidence(b.depth, c.depth_min_m, c.depth_max_m)
        pd_sen, pc_sen = patch_depth(b.depth, conf_px, c.patch_size)
        d_pred, e_pred = None, None
        if all_sensor and not self.training:
            pdepth, pconf = pd_sen, pc_sen
        else:
            if self.depth_estimator is not None:  # Depth Anything, full res
                d_est, c_est = self.depth_estimator(b.image)
                pd_est, pc_est = patch_depth(d_est, c_est, c.patch_size)
            else:
                d_pred, c_pred, e_pred = self.depth_head(X)  # [B, g*4, g*4]
                pd_est, pc_est = patch_depth(d_pred, c_pred, 4)  # [B, P]
            hd = b.has_depth[:, None]
            pdepth = torch.where(hd, pd_sen, pd_est)
            pconf = torch.where(hd, pc_sen, pc_est)
        aux = {}
        if self.training and d_pred is not None:
            target, valid = self._depth_target(d_pred, b.depth, conf_px, b.has_depth)
            aux["depth_loss"] = self._depth_loss(d_pred, target, valid)
            if e_pred is not None:
                aux["depth_conf_loss"] = depth_confidence_loss(e_pred, d_pred, target, valid)

        T_ex = camera_extrinsics(b.ee_pose, b.hand_to_camera)  # T_ex = psi(S_t) T_h2e
        pts = back_project(self.uv, pdepth, b.K, T_ex)  # P_t [B, P, 3] (Eq. 2)
        e_t = self.temporal(b.step)  # [B, d]
        m_hat = m + e_t[:, None, :]  # Eq. 3
        if not c.no_spatial_pe:
            m_hat = m_hat + self.e_spatial(fourier3d(pts, c.pe_fourier_bands))

        prop = None
        if c.use_proprio_token:
            R = b.ee_pose[:, :3, :3]
            s = torch.cat([b.ee_pose[:, :3, 3], R[:, :, 0], R[:, :, 1], b.gripper[:, None]], -1)
            prop = self.proprio(s.float())[:, None, :]
        q = self.q_ego[None].expand(B, -1, -1)
        kp_cond = None
        if self.keypoints is not None:
            kp = self.keypoints(b.image, self._cell_depth(b, conf_px, pdepth), b.K, T_ex)  # [B, n, 3] base
            rel = ((kp - b.ee_pose[:, None, :3, 3]) / 0.1).flatten(1).float()  # decimetres from the hand
            q = q + self.kp_to_queries(rel).view(B, c.ego_queries, -1)  # into the backbone (Eq. 6)
            kp_cond = self.kp_to_cond(rel).view(B, c.ego_queries, -1)  # and straight into C_ego
        world_in = None if c.no_world else m_hat.to(dt)
        prop_in = None if prop is None else prop.to(dt)
        z_ego = backbone(b.text_ids, b.text_mask, m.to(dt), world_in, prop_in, q.to(dt)).float()  # Eq. 6
        return Percept(m_hat, pts, pconf, e_t, z_ego, kp_cond, aux)

    def step_parts(self) -> StepParts:
        """This network's own compute parts (its modules as they are now: a part replaced since is seen)."""
        return StepParts(self.perceive, self.ego_retrieval, self.world_retrieval, self.sample)

    def _retrieve(
        self,
        parts: StepParts,
        z_ego: torch.Tensor,
        entry: torch.Tensor,
        ego: EgoBank,
        world_feat: torch.Tensor,
        world_occupied: torch.Tensor,
        kp_cond: torch.Tensor | None,
    ) -> Conditions:
        """C_ego (Eq. 8) from Z_ego [n, N, d] and the bank, C_world (Eq. 9) from C_ego and the world memory."""
        c, dt = self.cfg, self.compute_dtype  # both memories are float32; the retrievals read them in dt
        n = z_ego.shape[0]
        if c.no_ego:  # w/o ego memory: no bank
            ones = torch.ones(entry.shape[:2], dtype=torch.bool, device=entry.device)
            c_ego = parts.ego_retrieval(z_ego.to(dt), entry.to(dt), ones).float()
        else:
            L, N = ego.length, c.ego_queries
            c_ego = parts.ego_retrieval(
                z_ego.to(dt),
                ego.entries.flatten(1, 2).to(dt),
                ego.valid()[:, :, None].expand(n, L, N).reshape(n, L * N),
            ).float()  # Eq. 8
        if kp_cond is not None:
            c_ego = c_ego + kp_cond
        if c.no_world:
            c_world = self.null_world[None].expand(n, -1, -1)
        else:
            c_world = parts.world_retrieval(c_ego.to(dt), world_feat.to(dt), world_occupied).float()  # Eq. 9
        return Conditions(c_ego, c_world)

    def forward(
        self,
        mem: MemoryState,
        b: StepBatch,
        active: torch.Tensor,
        targets: torch.Tensor,
        generator: torch.Generator | None = None,
        repeats: int = 1,
        subgoal: torch.Tensor | None = None,
    ) -> tuple[dict[str, torch.Tensor], MemoryState]:
        """One teacher-forced training step (what DistributedDataParallel wraps):
        observe, then the diffusion loss on the active episodes' target chunks [B, T, A].
        `repeats` noise draws per observation share one observe() (see `diffusion_loss`).
        subgoal [B, 4]: the next-subgoal offset (x, y, z in units of subgoal_scale_m) and a 0/1 valid flag.
        Returns ({"diffusion", "depth", "subgoal"} losses, each unweighted, plus "depth_conf" (the depth
        head's confidence, `encoders.depth_confidence_loss`) when depth_conf_loss_weight > 0; and the new memory)."""
        cond, new_mem, aux = self.observe(mem, b, active=active)
        idx = active.nonzero()[:, 0]
        sel = Conditions(cond.ego[idx], cond.world[idx])
        l_diff = self.diffusion_loss(sel, targets[idx], generator, repeats=repeats)
        zero = l_diff * 0.0
        l_sub = zero
        if self.subgoal_head is not None and subgoal is not None:
            l_sub = self.subgoal_loss(sel, subgoal[idx])
        losses = {"diffusion": l_diff, "depth": aux.get("depth_loss", zero), "subgoal": l_sub}
        if self.cfg.depth_conf_loss_weight > 0:
            losses["depth_conf"] = aux.get("depth_conf_loss", zero)
        return losses, new_mem

    def predict_subgoal(self, cond: Conditions) -> torch.Tensor:
        """(C_ego, C_world) [B, N, d] each -> subgoal offset [B, 3] in units of subgoal_scale_m."""
        if self.subgoal_head is None:
            raise RuntimeError("this model has no subgoal head (subgoal_loss_weight = 0)")
        return self.subgoal_head(torch.cat([cond.ego.flatten(1), cond.world.flatten(1)], -1))

    def subgoal_loss(self, cond: Conditions, subgoal: torch.Tensor) -> torch.Tensor:
        """Mean squared error of the predicted subgoal offset over the steps that have one."""
        valid = subgoal[:, 3] > 0.5  # [B]
        err = ((self.predict_subgoal(cond) - subgoal[:, :3]) ** 2).mean(-1)  # [B]
        return (err * valid).sum() / valid.sum().clamp_min(1)

    def _cell_depth(self, b: StepBatch, conf_px: torch.Tensor, pdepth: torch.Tensor) -> torch.Tensor:
        """Depth per keypoint cell [B, h, w]: the sensor's where it is valid, else the patch depth."""
        c, s = self.cfg, self.cfg.keypoint_stride
        num = F.avg_pool2d((b.depth * conf_px).unsqueeze(1), s)[:, 0]
        den = F.avg_pool2d(conf_px.unsqueeze(1), s)[:, 0]
        r = c.patch_size // s
        coarse = pdepth.view(-1, c.grid, c.grid).repeat_interleave(r, 1).repeat_interleave(r, 2)
        ok = (den > 0.5) & b.has_depth[:, None, None]
        return torch.where(ok, num / den.clamp_min(1e-6), coarse)

    def _depth_target(
        self, d_pred: torch.Tensor, depth: torch.Tensor, conf_px: torch.Tensor, has_depth: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sensor depth at the learned head's resolution (mean of the valid pixels of each cell) and
        where it is a target (bool: sent, and over half the cell's pixels valid)."""
        s = depth.shape[-1] // d_pred.shape[-1]

        def pool(x: torch.Tensor) -> torch.Tensor:  # cells of s x s pixels; uneven ones (224 px onto 64 cells)
            if s * d_pred.shape[-1] == depth.shape[-1]:
                return F.avg_pool2d(x, s)
            return F.adaptive_avg_pool2d(x, (d_pred.shape[-2], d_pred.shape[-1]))

        num = pool((depth * conf_px).unsqueeze(1))[:, 0]
        den = pool(conf_px.unsqueeze(1))[:, 0]
        valid = (den > 0.5) & has_depth[:, None, None]
        return num / den.clamp_min(1e-6), valid

    def _depth_loss(self, d_pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """L1 of log-depth of the learned head against sensor depth (where sent and valid)."""
        if not valid.any():
            return d_pred.sum() * 0.0
        return (d_pred.clamp_min(1e-3).log() - target.clamp_min(1e-3).log()).abs()[valid].mean()

    # ---- action expert ---------------------------------------------------------------------------
    def null_conditions(self, B: int) -> Conditions:
        return Conditions(self.null_ego[None].expand(B, -1, -1), self.null_world[None].expand(B, -1, -1))

    def condition_dropout(self, B: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Which of B training samples see the null C_ego / C_world (bool [B] each, on the CPU): each
        condition independently with p = cond_dropout (Appendix), and with p = cfg_joint_dropout both
        together, so that CFG's unconditional branch (both null) is trained in
        cfg_joint_dropout + (1 - cfg_joint_dropout) cond_dropout^2 of the samples."""
        p = self.cfg.cond_dropout
        drop_e = torch.rand(B, generator=generator) < p
        drop_w = torch.rand(B, generator=generator) < p
        if self.cfg.cfg_joint_dropout > 0:  # drawn after the independent ones: without it the stream is unchanged
            both = torch.rand(B, generator=generator) < self.cfg.cfg_joint_dropout
            drop_e, drop_w = drop_e | both, drop_w | both
        return drop_e, drop_w

    def diffusion_loss(
        self, cond: Conditions, actions: torch.Tensor, generator: torch.Generator | None = None, repeats: int = 1
    ) -> torch.Tensor:
        """L_act = E || eps - eps_theta(a_k, k, C_ego, C_world) ||^2 with condition dropout (Appendix;
        `condition_dropout`).
        actions [B, T, A] normalised to [-1, 1].

        repeats R > 1 draws R (k, eps) pairs per observation (CogACT's "repeated diffusion steps"):
        the expectation over noise is estimated R times more precisely for the price of R denoiser
        passes, while the conditioning (vision, backbone, memories: most of the cost) runs once."""
        goal = self.goal_condition(cond)  # [B, 3] or None, before repeating
        if repeats > 1:
            cond = Conditions(cond.ego.repeat(repeats, 1, 1), cond.world.repeat(repeats, 1, 1))
            actions = actions.repeat(repeats, 1, 1)
            goal = None if goal is None else goal.repeat(repeats, 1)
        B = actions.shape[0]
        dev = actions.device
        drop_e, drop_w = (d.to(dev)[:, None, None] for d in self.condition_dropout(B, generator))
        null = self.null_conditions(B)
        c_ego = torch.where(drop_e, null.ego, cond.ego)
        c_world = torch.where(drop_w, null.world, cond.world)
        keep = ~(drop_e | drop_w)[:, 0, 0]  # [B]: goal only with both conditions
        k = self.scheduler.sample_timesteps(B, generator, dev)
        eps = torch.randn(actions.shape, generator=generator).to(dev)
        a_k = self.scheduler.add_noise(actions, eps, k)
        return F.mse_loss(self.denoiser(a_k, k, c_ego, c_world, goal, keep), eps)

    def goal_condition(self, cond: Conditions) -> torch.Tensor | None:
        """The denoiser's global condition (config `subgoal_cond`): the predicted subgoal [B, 3],
        detached so that only the subgoal loss trains its head; None when the option is off."""
        if not self.cfg.subgoal_cond:
            return None
        return self.predict_subgoal(cond).detach()

    def guidance_inputs(
        self, cond: Conditions, scale: float
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """The denoiser's conditions for classifier-free guidance at `scale`: (C_ego, C_world, goal, goal_keep)
        of the B conditional rows, then (s != 1) B unconditional ones: null conditions, no goal."""
        B = cond.ego.shape[0]
        goal = self.goal_condition(cond)  # [B, 3] or None
        keep = torch.ones(B, dtype=torch.bool, device=cond.ego.device)
        if scale == 1.0:
            return cond.ego, cond.world, goal, keep
        null = self.null_conditions(B)
        return (
            torch.cat([cond.ego, null.ego]),
            torch.cat([cond.world, null.world]),
            None if goal is None else torch.cat([goal, goal]),
            torch.cat([keep, torch.zeros_like(keep)]),  # unconditional: no goal
        )

    def inference_scheduler(self, steps: int | None = None) -> DDIMScheduler:
        """The DDIM scheduler of `steps` inference steps (default the config's), the config's spacing."""
        sched = DDIMScheduler(self.cfg.train_timesteps)
        sched.set_timesteps(self.cfg.ddim_steps if steps is None else steps, self.cfg.ddim_spacing)
        return sched

    @torch.no_grad()
    def sample(
        self, cond: Conditions, noise: torch.Tensor, steps: int | None = None, cfg_scale: float | None = None
    ) -> torch.Tensor:
        """DDIM + classifier-free guidance: eps = eps_u + s (eps_c - eps_u); s = 1 is the conditional
        branch alone. noise [B, T, A] -> normalised actions [B, T, A]."""
        s = self.cfg.cfg_scale if cfg_scale is None else cfg_scale
        sched = self.inference_scheduler(steps)
        c_ego, c_world, goal, keep = self.guidance_inputs(cond, s)
        dt = self.compute_dtype  # the denoiser runs in it; the DDIM update (scheduler) stays float32
        ctx = self.denoiser.prepare(c_ego.to(dt), c_world.to(dt), goal, keep)  # the conditions' share, once
        t_emb = self.denoiser.time_embedding(sched.timesteps.to(noise.device))  # [steps, dim]

        def denoise(x: torch.Tensor, i: int, k: int) -> torch.Tensor:
            return self.denoiser.denoise(x.to(dt), t_emb[i : i + 1], ctx).float()

        return guided_ddim(denoise, noise, sched, s)


def guided_ddim(
    denoise: Callable[[torch.Tensor, int, int], torch.Tensor], noise: torch.Tensor, sched: DDIMScheduler, scale: float
) -> torch.Tensor:
    """The DDIM loop with classifier-free guidance (Eq. 11): at the i-th timestep k, eps from one call
    `denoise(x, i, k)` on the conditional rows and, for scale != 1, the unconditional ones stacked below them
    ([a; a], as `AtlasVLA.guidance_inputs` orders the conditions), eps = eps_u + s (eps_c - eps_u); then the
    scheduler's update. noise [B, T, A] -> a_0 [B, T, A]."""
    guided = scale != 1.0
    a = noise
    for i, k in enumerate(sched.timesteps.tolist()):
        eps = denoise(torch.cat([a, a]) if guided else a, i, k)
        if guided:
            e_c, e_u = eps.chunk(2)
            eps = e_u + scale * (e_c - e_u)
        a = sched.step(eps, k, a)
    return a
