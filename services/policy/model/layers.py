"""Building blocks shared by the two experts: joint attention over the backbone KV cache, MLPs, RoPE.

The joint attention is eq. (joint_attention) of the paper: the expert's queries attend to the
concatenation of the backbone layer's keys/values (after learned ``d_head x d_head`` projections
``W_K``, ``W_V``, shared by all heads of a layer) and the expert's own keys/values. The backbone keys
come from the KV cache, i.e. after Qwen3's k-norm and MRoPE at their own positions; the expert's
own queries/keys get MRoPE at positions that continue after the backbone sequence.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from transformers.models.qwen3_vl.modeling_qwen3_vl import (
    Qwen3VLTextRMSNorm,
    Qwen3VLTextRotaryEmbedding,
    apply_rotary_pos_emb,
)

RMSNorm = Qwen3VLTextRMSNorm

__all__ = [
    "RMSNorm",
    "SwiGLU",
    "MLP2",
    "JointAttention",
    "ExpertRotary",
    "sinusoidal_embedding",
    "text_positions",
]


class SwiGLU(nn.Module):
    """Qwen3's gated MLP (gate, up, down; no biases)."""

    def __init__(self, hidden: int, intermediate: int) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(hidden, intermediate, bias=False)
        self.up_proj = nn.Linear(hidden, intermediate, bias=False)
        self.down_proj = nn.Linear(intermediate, hidden, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class MLP2(nn.Module):
    """Two-layer MLP (Linear, SiLU, Linear) used to embed continuous inputs as tokens."""

    def __init__(self, d_in: int, d_out: int, d_hidden: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden or d_out)
        self.fc2 = nn.Linear(d_hidden or d_out, d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.silu(self.fc1(x)))


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """DiT/ADM sinusoidal embedding of (...,) timesteps to (..., dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[..., None] * freqs
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = F.pad(emb, (0, 1))
    return emb


def text_positions(start: torch.Tensor, length: int) -> torch.Tensor:
    """MRoPE position ids (3, B, length) for text-like tokens: t = h = w = start + i."""
    pos = start[:, None] + torch.arange(length, device=start.device)[None, :]
    return pos[None].expand(3, -1, -1)


class ExpertRotary(nn.Module):
    """Interleaved MRoPE cos/sin, the backbone's own rotary embedding (same theta and sections)."""

    def __init__(self, qwen_text_config) -> None:
        super().__init__()
        self.rope = Qwen3VLTextRotaryEmbedding(qwen_text_config)

    def forward(self, x: torch.Tensor, position_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.rope(x, position_ids)


class JointAttention(nn.Module):
    """Expert attention over ``concat[K_B W_K, K_self]`` and ``concat[V_B W_V, V_self]``.

    ``num_heads`` must be a multiple of the backbone's KV heads; head ``m`` reads backbone KV head
    ``m // (num_heads / n_kv)`` (one to one in the paper: 8 expert heads, 8 KV heads).
    """

    def __init__(self, hidden: int, num_heads: int, head_dim: int, n_backbone_kv: int, eps: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.kv_groups = num_heads // n_backbone_kv
        self.q_proj = nn.Linear(hidden, num_heads * head_dim, bias=False)
        self.k_proj = nn.Linear(hidden, num_heads * head_dim, bias=False)
        self.v_proj = nn.Linear(hidden, num_heads * head_dim, bias=False)
        self.o_proj = nn.Linear(num_heads * head_dim, hidden, bias=False)
        self.q_norm = RMSNorm(head_dim, eps=eps)
        self.k_norm = RMSNorm(head_dim, eps=eps)
        # W_K, W_V of eq. (joint_attention): d_head x d_head, identity at init so a pretrained
        # backbone's keys/values are read as they are until training aligns the two spaces.
        self.backbone_k_proj = nn.Linear(head_dim, head_dim, bias=False)
        self.backbone_v_proj = nn.Linear(head_dim, head_dim, bias=False)
        self.reset_backbone_projections()

    def reset_backbone_projections(self) -> None:
        if self.backbone_k_proj.weight.device.type == "meta":
            return
        with torch.no_grad():
            self.backbone_k_proj.weight.copy_(torch.eye(self.head_dim))
            self.backbone_v_proj.weight.copy_(torch.eye(self.head_dim))

    def project(
        self,
        x: torch.Tensor,
        rope: tuple[torch.Tensor, torch.Tensor],
        backbone_k: torch.Tensor,
        backbone_v: torch.Tensor,
        key_mask: torch.Tensor,
        self_key_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Queries, joint keys/values (projected backbone KV then own KV) and the key validity (B, L + S)."""
        B, S, _ = x.shape
        shape = (B, S, self.num_heads, self.head_dim)
        q = self.q_norm(self.q_proj(x).view(shape)).transpose(1, 2)
        k = self.k_norm(self.k_proj(x).view(shape)).transpose(1, 2)
        v = self.v_proj(x).view(shape).transpose(1, 2)
        cos, sin = rope
        q, k = apply_rotary_pos_emb(q, k, cos, sin)
        bk = self.backbone_k_proj(backbone_k.to(x.dtype))
        bv = self.backbone_v_proj(backbone_v.to(x.dtype))
        if self.kv_groups > 1:
            bk = bk.repeat_interleave(self.kv_groups, dim=1)
            bv = bv.repeat_interleave(self.kv_groups, dim=1)
        keys = torch.cat([bk, k], dim=2)
        values = torch.cat([bv, v], dim=2)
        own = self_key_mask if self_key_mask is not None else key_mask.new_ones(B, S)
        return q, keys, values, torch.cat([key_mask, own], dim=1)

    @staticmethod
    def attend(q: torch.Tensor, keys: torch.Tensor, values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """The attention kernel (SDPA); the trainer swaps in FlexAttention by replacing this."""
        return F.scaled_dot_product_attention(q, keys, values, attn_mask=valid[:, None, None, :])

    def forward(
        self,
        x: torch.Tensor,
        rope: tuple[torch.Tensor, torch.Tensor],
        backbone_k: torch.Tensor,
        backbone_v: torch.Tensor,
        key_mask: torch.Tensor,
        self_key_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """x (B, S, D); backbone_k/v (B, H_kv, L, d); key_mask (B, L) True = real backbone token."""
        B, S, _ = x.shape
        q, keys, values, valid = self.project(x, rope, backbone_k, backbone_v, key_mask, self_key_mask)
        out = self.attend(q, keys, values, valid)
        return self.o_proj(out.transpose(1, 2).reshape(B, S, -1))
