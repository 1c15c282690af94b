"""Transformer building blocks shared by the encoders, the backbone, the retrievals and the DiT."""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import torch
import torch.nn as nn
import torch.nn.functional as F

T = TypeVar("T")


def tracing() -> bool:
    """Whether the code runs under a tracer, compiler or exporter (which should record the plain modules)."""
    if torch.jit.is_tracing() or torch.compiler.is_compiling():
        return True
    onnx = sys.modules.get("torch.onnx")
    return onnx is not None and onnx.is_in_onnx_export()


def fast_inference(x: torch.Tensor) -> bool:
    """Whether a call on x may take the inference kernels below: no autograd, on the CPU, not `tracing`."""
    return not torch.is_grad_enabled() and x.device.type == "cpu" and not tracing()


def derived(owner: nn.Module, name: str, sources: tuple[torch.Tensor, ...], make: Callable[[], T]) -> T:
    """A value computed from `sources` (parameters of `owner`), kept on the module until one of them
    changes: in place (optimizer step, load_state_dict: the version counter moves) or by replacement
    (.to(), .data =: the storage moves). Not part of the state dict. Under `tracing`, computed and not kept; under
    the TorchScript tracer (the ONNX export) computed outside the trace, so a graph holds the value as a constant
    (e.g. `Attention.context_folding`'s float32 product) instead of the float64 ops that make it."""
    if tracing():
        if torch.jit.is_tracing():
            state = torch._C._get_tracing_state()
            torch._C._set_tracing_state(None)  # type: ignore[attr-defined]  # not in the stubs
            try:
                with torch.no_grad():
                    return make()
            finally:
                torch._C._set_tracing_state(state)  # type: ignore[attr-defined]
        return make()
    key = tuple((t.data_ptr(), t._version, t.dtype, t.device) for t in sources)
    entry = owner.__dict__.get(name)
    if entry is None or entry[0] != key:
        with torch.inference_mode(False), torch.no_grad():  # a normal tensor, usable in any later mode
            entry = (key, make())
        owner.__dict__[name] = entry
    return entry[1]


PRECISIONS: dict[str, torch.dtype] = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def kept_copies(w: torch.Tensor) -> bool:
    """Whether the inference kernels keep re-laid-out copies of weight w (`Linear.weight_t`, the packed Q/K/V
    of `Attention.qkv_weight_t`): in `fast_inference` and for float32 weights only. Those copies pay on the
    small float32 `tiny` model; a model served in bfloat16 (the 8.95 B `paper`) keeps ONE copy of its weights."""
    return fast_inference(w) and w.dtype == torch.float32


def addmm_rows(x: torch.Tensor, wt: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """x [..., K] @ wt [K, N] (+ bias [N]) -> [..., N] as one matmul over all leading dimensions."""
    x2 = x.reshape(-1, x.shape[-1])
    y = torch.mm(x2, wt) if bias is None else torch.addmm(bias, x2, wt)
    return y.view(*x.shape[:-1], wt.shape[1])


class Linear(nn.Linear):
    """nn.Linear (same parameters, init and state dict); in `fast_inference` it multiplies by a kept
    transposed copy of its weight, the layout the CPU GEMM runs fastest with on few rows."""

    def weight_t(self) -> torch.Tensor:
        """The weight as [in, out]: the kept contiguous copy where `kept_copies`, else a transposed view."""
        if not kept_copies(self.weight):
            return self.weight.t()
        return derived(self, "_weight_t", (self.weight,), lambda: self.weight.t().contiguous())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not fast_inference(x):
            return F.linear(x, self.weight, self.bias)
        return addmm_rows(x, self.weight_t(), self.bias)


GELU_C = 2.0 * math.sqrt(2.0 / math.pi)
FOLD_MAX_RATIO = 4  # `Attention.folds_cheaply`


def gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    """F.gelu(x, approximate="tanh") as x * sigmoid(2 c (x + 0.044715 x^3)), c = sqrt(2 / pi): the same
    function (0.5 (1 + tanh z) = sigmoid(2 z)) in vectorised elementwise ops, about twice as fast on the CPU
    as the fused kernel at these sizes. For inference: the ops run in place on a temporary. Under the
    TorchScript tracer (the ONNX export) it is F.gelu, which exports as one Gelu node instead of six."""
    if torch.jit.is_tracing():
        return F.gelu(x, approximate="tanh")
    z = torch.mul(x, x).mul_(GELU_C * 0.044715).add_(GELU_C).mul_(x)
    return z.sigmoid_().mul_(x)


class GELUTanh(nn.GELU):
    """nn.GELU(approximate="tanh"), evaluated by `gelu_tanh` in `fast_inference`."""

    def __init__(self) -> None:
        super().__init__(approximate="tanh")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return gelu_tanh(x) if fast_inference(x) else F.gelu(x, approximate="tanh")


def layer_norm(norm: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
    """norm(x) without the module call."""
    return F.layer_norm(x, norm.normalized_shape, norm.weight, norm.bias, norm.eps)


def multi_head_attention(qkv: torch.Tensor, heads: int, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Attention from stacked projections qkv [B, L, 3 D] (Q, K, V side by side) -> [B, L, D] (heads merged).
    mask: bool [B, L] (True = key may be attended) or None."""
    B, L, D3 = qkv.shape
    q, k, v = qkv.view(B, L, 3, heads, D3 // (3 * heads)).permute(2, 0, 3, 1, 4).unbind(0)
    attn_mask = None if mask is None else mask[:, None, None, :]
    y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)  # [B, heads, L, Dh]
    return y.transpose(1, 2).reshape(B, L, D3 // 3)


class Attention(nn.Module):
    """Multi-head attention; self-attention when `context` is None.

    mask: bool [B, Lk] (True = key may be attended) or None.
    Self-attention projects Q, K and V with one matmul (`qkv_weight_t`).
    """

    def __init__(self, dim: int, heads: int, context_dim: int | None = None) -> None:
        super().__init__()
        self.heads = heads
        cdim = context_dim or dim
        self.q = Linear(dim, dim)
        self.k = Linear(cdim, dim)
        self.v = Linear(cdim, dim)
        self.out = Linear(dim, dim)

    def qkv_weight_t(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The Q, K and V projections side by side, for self-attention: weight [D, 3 D] (transposed as in
        `Linear.weight_t`), bias [3 D]."""
        q, k, v = self.q, self.k, self.v

        def stack() -> tuple[torch.Tensor, torch.Tensor]:
            return torch.cat([q.weight, k.weight, v.weight]).t(), torch.cat([q.bias, k.bias, v.bias])

        def packed() -> tuple[torch.Tensor, torch.Tensor]:
            w, b = stack()
            return w.contiguous(), b

        if not kept_copies(q.weight):
            return stack()
        sources = (q.weight, k.weight, v.weight, q.bias, k.bias, v.bias)
        return derived(self, "_qkv_t", sources, packed)

    def context_folding(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Weight [Dc, h D + h + h D] and bias of the matmul that turns context tokens into `FixedContext`'s
        per-head A_h, a_h and V_h W_out,h^T: with s = 1 / sqrt(dh) and the per-head slices W_h (rows of
        W_q, W_k, W_v; columns of W_out),
          A_h    = C (s W_k,h^T W_q,h) + s b_k,h W_q,h       a_h = C (s W_k,h^T b_q,h) + s b_k,h . b_q,h
          V_h W_out,h^T = C (W_v,h^T W_out,h^T) + b_v,h W_out,h^T.
        Products in float64, kept (`derived`) while the weights stay the same."""
        q, k, v, o = self.q, self.k, self.v, self.out
        h = self.heads

        def fold() -> tuple[torch.Tensor, torch.Tensor]:
            D, dh = q.weight.shape[0], q.weight.shape[0] // h
            s = 1.0 / math.sqrt(dh)
            wq, wk, wv = (t.weight.double().view(h, dh, -1) for t in (q, k, v))  # [h, dh, in]
            bq, bk, bv = (t.bias.double().view(h, dh) for t in (q, k, v))
            wo = o.weight.double().view(D, h, dh).permute(1, 2, 0)  # [h, dh, D]: W_out,h^T
            w = torch.cat(
                [
                    s * torch.einsum("hdc,hde->che", wk, wq).flatten(1),
                    s * torch.einsum("hdc,hd->ch", wk, bq),
                    torch.einsum("hdc,hde->che", wv, wo).flatten(1),
                ],
                1,
            )
            b = torch.cat(
                [
                    s * torch.einsum("hd,hde->he", bk, wq).flatten(),
                    s * (bk * bq).sum(1),
                    torch.einsum("hd,hde->he", bv, wo).flatten(),
                ]
            )
            return w.to(q.weight.dtype), b.to(q.weight.dtype)

        return derived(self, "_context_folding", (q.weight, k.weight, v.weight, o.weight, q.bias, k.bias, v.bias), fold)

    def folds_cheaply(self) -> bool:
        """Whether `context_folding`'s weight ([Dc, 2 h D + h]) is at most FOLD_MAX_RATIO x the K, V, Q and
        out projections' ([Dc, 2 D] + [D, 2 D]): `tiny`'s 4 heads of 128 fold at 2x, the `paper` DiT's 16 heads
        of 1024 would at 8x (1.9 GB over its 14 blocks), so there `ProjectedContext` serves instead."""
        D, Dc, h = self.q.weight.shape[0], self.k.weight.shape[1], self.heads
        return Dc * (2 * h * D + h) <= FOLD_MAX_RATIO * (2 * Dc * D + 2 * D * D)

    def self_attend(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Self-attention of x [B, L, D] -> [B, L, D]."""
        return self.out(multi_head_attention(addmm_rows(x, *self.qkv_weight_t()), self.heads, mask))

    def forward(
        self, x: torch.Tensor, context: torch.Tensor | None = None, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        if context is None:
            return self.self_attend(x, mask)
        B, Lq, D = x.shape
        Lk = context.shape[1]
        h = self.heads
        q = self.q(x).view(B, Lq, h, D // h).transpose(1, 2)
        k = self.k(context).view(B, Lk, h, D // h).transpose(1, 2)
        v = self.v(context).view(B, Lk, h, D // h).transpose(1, 2)
        attn_mask = None if mask is None else mask[:, None, None, :]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        return self.out(y.transpose(1, 2).reshape(B, Lq, D))


def absorbed_cross_attention(
    attn: Attention, x: torch.Tensor, ctx: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Exactly `attn(x, ctx, mask)` for few queries over a long context, without projecting the context.

    Per head h: q_h K_h^T = (q_h W_k,h) ctx^T  (the key bias adds a per-query constant: softmax-invariant)
    and softmax . V_h = (softmax . ctx) W_v,h^T + b_v,h  (attention weights sum to one).
    Cost O(Lq * heads * M * D) instead of O(M * D^2): for 4 intent queries over ~1000 world-memory
    tokens that is ~10x less work, and it is what makes batching episodes pay off on a CPU.
    x [B, Lq, D], ctx [B, M, Dc], mask bool [B, M] -> [B, Lq, D].
    """
    B, Lq, D = x.shape
    h, dh = attn.heads, D // attn.heads
    Dc = ctx.shape[-1]
    # rows (query l, head h) throughout, every product one batched matmul (per head for the projections,
    # per episode for the context): no einsum, and no copy of the context into another layout
    q = attn.q(x).view(B * Lq, h, dh).transpose(0, 1)  # [h, B Lq, dh]
    qk = torch.bmm(q, attn.k.weight.view(h, dh, Dc)).transpose(0, 1).reshape(B, Lq * h, Dc) / math.sqrt(dh)
    scores = torch.bmm(qk, ctx.transpose(1, 2))  # [B, Lq h, M]
    if mask is not None:
        scores = scores.masked_fill(~mask[:, None, :], float("-inf"))
    pc = torch.bmm(scores.softmax(-1), ctx).view(B * Lq, h, Dc).transpose(0, 1)  # [h, B Lq, Dc]
    o = torch.bmm(pc, attn.v.weight.view(h, dh, Dc).transpose(1, 2))  # [h, B Lq, dh]
    o = o.transpose(0, 1).reshape(B, Lq, D)
    return attn.out(o + attn.v.bias)


@dataclass
class FixedContext:
    """An `Attention` over a context that many calls share, folded into two matmuls per call.

    Per head h, with the context's keys K_h = C W_k,h^T + b_k,h and values V_h = C W_v,h^T + b_v,h:
      softmax((x W_q,h^T + b_q,h) K_h^T / sqrt(dh)) V_h W_out,h^T  =  softmax(x A_h^T + a_h) (V_h W_out,h^T)
    with A_h = K_h W_q,h / sqrt(dh) [N, D] and a_h = K_h b_q,h / sqrt(dh) [N]; summed over heads, plus b_out.
    All three (A, a, V W_out^T) are one matmul of the context with `Attention.context_folding`.
    Exact for every query x; worth it when the context has few tokens (N heads << D) and is attended often.
    """

    scores_w: torch.Tensor  # [B, heads * N, D]   A_h stacked
    scores_b: torch.Tensor  # [B, heads * N, 1]   a_h
    values: torch.Tensor  # [B, heads * N, D]     V_h W_out,h^T stacked
    bias: torch.Tensor  # [D]                     b_out
    heads: int

    @staticmethod
    def of(attn: Attention, ctx: torch.Tensor) -> "FixedContext":
        """attn folded over the context ctx [B, N, Dc]."""
        B, N, Dc = ctx.shape
        h, D = attn.heads, attn.out.weight.shape[0]
        w, b = attn.context_folding()
        y = torch.addmm(b, ctx.reshape(B * N, Dc), w)  # [B N, h D + h + h D]

        def per_head(cols: torch.Tensor, width: int) -> torch.Tensor:  # [B N, h width] -> [B, h N, width]
            return cols.reshape(B, N, h, width).transpose(1, 2).reshape(B, h * N, width)

        scores_w = per_head(y[:, : h * D], D)
        scores_b = per_head(y[:, h * D : h * D + h], 1)
        values = per_head(y[:, h * D + h :], D)
        return FixedContext(scores_w, scores_b, values, attn.out.bias, h)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Queries x [B, Lq, D] -> the attention's output [B, Lq, D]. The scores are laid out keys-first,
        [B, heads, N, Lq], so the softmax over N runs along contiguous query rows."""
        B, Lq, _ = x.shape
        s = torch.baddbmm(self.scores_b, self.scores_w, x.transpose(1, 2))  # [B, heads * N, Lq]
        p = s.view(B, self.heads, -1, Lq).softmax(2).view(B, -1, Lq)
        return torch.baddbmm(self.bias, p.transpose(1, 2), self.values)


@dataclass
class ProjectedContext:
    """An `Attention` over a context that many calls share, its keys and values projected once: what
    `FixedContext` does for wide attentions, where folding would outweigh the projections (`folds_cheaply`).
    The same function: softmax(q K_h^T / sqrt(dh)) V_h per head, then the output projection."""

    attn: Attention
    k: torch.Tensor  # [B, heads, N, dh]
    v: torch.Tensor  # [B, heads, N, dh]

    @staticmethod
    def of(attn: Attention, ctx: torch.Tensor) -> "ProjectedContext":
        """attn's keys and values of the context ctx [B, N, Dc]."""
        B, N, _ = ctx.shape
        h, D = attn.heads, attn.q.weight.shape[0]
        k, v = (p(ctx).view(B, N, h, D // h).transpose(1, 2) for p in (attn.k, attn.v))
        return ProjectedContext(attn, k, v)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Queries x [B, Lq, D] -> the attention's output [B, Lq, D]."""
        B, Lq, D = x.shape
        h = self.attn.heads
        q = self.attn.q(x).view(B, Lq, h, D // h).transpose(1, 2)
        y = F.scaled_dot_product_attention(q, self.k, self.v)
        return self.attn.out(y.transpose(1, 2).reshape(B, Lq, D))


def shared_context(attn: Attention, ctx: torch.Tensor) -> "FixedContext | ProjectedContext":
    """attn over a context ctx [B, N, Dc] that many calls share: folded (`FixedContext`) where that is cheap,
    else with its keys and values projected once (`ProjectedContext`)."""
    return FixedContext.of(attn, ctx) if attn.folds_cheaply() else ProjectedContext.of(attn, ctx)


def zero_init_mlp(n_in: int, hidden: int, n_out: int, act: nn.Module) -> nn.Sequential:
    """Linear -> act -> Linear whose output layer starts at zero: a path added to a trained network
    that changes nothing until it trains."""
    first, last = Linear(n_in, hidden), Linear(hidden, n_out)
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    return nn.Sequential(first, act, last)


class FeedForward(nn.Module):
    def __init__(self, dim: int, mult: float = 4.0) -> None:
        super().__init__()
        hidden = int(dim * mult)
        self.net = nn.Sequential(Linear(dim, hidden), GELUTanh(), Linear(hidden, dim))

    @property
    def input_layer(self) -> Linear:
        """The first projection (dim -> hidden)."""
        layer = self.net[0]
        assert isinstance(layer, Linear)
        return layer

    @property
    def output_layer(self) -> Linear:
        """The last projection (hidden -> dim)."""
        layer = self.net[-1]
        assert isinstance(layer, Linear)
        return layer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class EncoderBlock(nn.Module):
    """Pre-norm transformer block: x + SelfAttn(LN x), x + FFN(LN x)."""

    def __init__(self, dim: int, heads: int, mult: float = 4.0) -> None:
        super().__init__()
        self.n1, self.attn = nn.LayerNorm(dim), Attention(dim, heads)
        self.n2, self.ffn = nn.LayerNorm(dim), FeedForward(dim, mult)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.n1(x), mask=mask)
        return x + self.ffn(self.n2(x))

    def forward_last(self, x: torch.Tensor, n: int, mask: torch.Tensor | None = None) -> torch.Tensor:
        """`forward(x, mask)[:, -n:]` without the other rows: x [B, L, D] -> [B, n, D]. Every token is still
        a key and a value; only the last n are queries, so the other rows' attention output and FFN (which
        nothing downstream of a final block reads) are never computed."""
        h = self.n1(x)
        y = x[:, -n:] + self.attn(h[:, -n:], h, mask=mask)  # the self-attention's last n rows
        return y + self.ffn(self.n2(y))


class CrossBlock(nn.Module):
    """Query tokens read a context: x + CrossAttn(LN x, ctx), then x + FFN(LN x); a final AddNorm
    as in Eq. 9's AddNorm(FFN(IntentAttn(.)))."""

    def __init__(self, dim: int, heads: int, mult: float = 4.0) -> None:
        super().__init__()
        self.nq, self.nc, self.attn = nn.LayerNorm(dim), nn.LayerNorm(dim), Attention(dim, heads)
        self.n2, self.ffn = nn.LayerNorm(dim), FeedForward(dim, mult)
        self.norm_out = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        q, c = self.nq(x), self.nc(ctx)
        if c.shape[1] > 4 * x.shape[1] * self.attn.heads:  # long context: never project it (same result)
            x = x + absorbed_cross_attention(self.attn, q, c, mask)
        else:
            x = x + self.attn(q, c, mask)
        return self.norm_out(x + self.ffn(self.n2(x)))


def sinusoidal(x: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal features of a scalar per element: x [...] -> [..., dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=x.device) / half)
    args = x.float()[..., None] * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def fourier3d(p: torch.Tensor, bands: int, scale: float = 1.0) -> torch.Tensor:
    """NeRF-style Fourier features of 3D points p [..., 3] (metres) -> [..., 3 + 6*bands]."""
    freqs = (2.0 ** torch.arange(bands, dtype=p.dtype, device=p.device)) * math.pi / scale
    a = p[..., None] * freqs  # [..., 3, bands]
    return torch.cat([p, torch.sin(a).flatten(-2), torch.cos(a).flatten(-2)], dim=-1)
