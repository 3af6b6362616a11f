"""The DiT action expert: denoises a chunk of h = 32 48-D actions while reading the backbone's cache.

Layer ``l`` attends jointly to its own tokens and to backbone layer ``2l``'s keys/values through
learned ``d_head x d_head`` projections (:class:`~services.policy.model.layers.JointAttention`). The
flow timestep is embedded sinusoidally, passed through a two-layer MLP, and injected with AdaLN-Zero
(DiT): every block starts as the identity. The timestep is *per token*, because with training-time
RTC the committed prefix is clean (eta = 1) while the suffix is noisy. Expert tokens sit at MRoPE
positions that continue after the backbone prompt (interleaved MRoPE, text-like t = h = w).

With ``act_point.enabled`` the point where the hand should act (normalised head-camera coordinates,
from the backbone's pointer) is Fourier-embedded and added to that conditioning, zero-initialised so
a checkpoint trained without it starts out unchanged. With ``act_point.reach`` the same point, seen
from each wrist (:mod:`services.policy.model.reach`), is embedded too and added both to the
conditioning and to every action token, again from zero; with ``act_point.reach_direction`` the
expert's last hidden state also gives per step and hand three gains along the unit reach vector,
added to the velocity's wrist-position dimensions (zero-initialised as well); with
``act_point.reach_fraction`` one fraction per step and hand of the whole reach vector (``lam * r``,
in normalised action units), so lam = 1 is the action that puts the wrist on the point.
"""

from __future__ import annotations

import torch
from torch import nn

from services.policy.model.backbone import BackboneOutput
from services.policy.model.config import EgoSteerConfig
from services.policy.model.layers import ExpertRotary, JointAttention, SwiGLU, sinusoidal_embedding, text_positions
from services.policy.model.reach import ReachEmbedding, reach_directions, reach_metres
from shared.layout import HAND_SLICES


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


class DiTBlock(nn.Module):
    """AdaLN-Zero transformer block with joint attention to one backbone layer."""

    def __init__(self, hidden: int, intermediate: int, num_heads: int, head_dim: int, n_kv: int, eps: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.attn = JointAttention(hidden, num_heads, head_dim, n_kv, eps)
        self.norm2 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.mlp = SwiGLU(hidden, intermediate)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 6 * hidden))

    def forward(
        self,
        x: torch.Tensor,
        c: torch.Tensor,
        rope: tuple[torch.Tensor, torch.Tensor],
        bk: torch.Tensor,
        bv: torch.Tensor,
        key_mask: torch.Tensor,
    ) -> torch.Tensor:
        sh1, sc1, g1, sh2, sc2, g2 = self.adaLN_modulation(c).chunk(6, dim=-1)
        x = x + g1 * self.attn(modulate(self.norm1(x), sh1, sc1), rope, bk, bv, key_mask)
        x = x + g2 * self.mlp(modulate(self.norm2(x), sh2, sc2))
        return x


class PointEmbedding(nn.Module):
    """(B, 2) normalised image point -> (B, D): Fourier features, then a two-layer MLP whose last layer
    starts at zero (the conditioning it is added to is unchanged until training moves it)."""

    def __init__(self, hidden: int, bands: int) -> None:
        super().__init__()
        self.bands = bands  # frequencies pi * 2^k, computed in forward (no buffer: checkpoints load on meta)
        self.mlp = nn.Sequential(nn.Linear(2 + 4 * bands, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, uv: torch.Tensor) -> torch.Tensor:
        x = 2.0 * uv.float() - 1.0
        freqs = torch.pi * 2.0 ** torch.arange(self.bands, device=x.device, dtype=torch.float32)
        ang = x[..., None] * freqs  # (B, 2, bands)
        feats = torch.cat([x, ang.sin().flatten(1), ang.cos().flatten(1)], dim=-1)
        return self.mlp(feats.to(self.mlp[0].weight.dtype))


class ActionExpert(nn.Module):
    def __init__(self, config: EgoSteerConfig, qwen_text_config) -> None:
        super().__init__()
        ex, b = config.action_expert, config.backbone
        self.cfg = ex
        self.time_scale = config.flow.time_embed_scale
        self.layer_map = ex.backbone_layers()  # f(l) = 2l
        D = ex.hidden_size
        self.action_in = nn.Linear(config.inputs.action_dim, D)
        self.time_mlp = nn.Sequential(nn.Linear(D, D), nn.SiLU(), nn.Linear(D, D))
        self.blocks = nn.ModuleList(
            DiTBlock(D, ex.intermediate_size, ex.num_heads, ex.head_dim, b.num_key_value_heads, ex.rms_norm_eps)
            for _ in range(ex.num_layers)
        )
        self.final_norm = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Sequential(nn.SiLU(), nn.Linear(D, 2 * D))
        self.action_out = nn.Linear(D, config.inputs.action_dim)
        self.rotary = ExpertRotary(qwen_text_config)
        ap = config.act_point
        self.point_embed = PointEmbedding(D, ap.fourier_bands) if ap.enabled else None
        self.reach_embed = ReachEmbedding(D) if ap.enabled and ap.reach else None
        self.reach_gain = nn.Linear(D, 6) if self.reach_embed is not None and ap.reach_direction else None
        self.reach_fraction = nn.Linear(D, 2) if self.reach_embed is not None and ap.reach_fraction else None
        self.reach_scale_m = ap.reach_scale_m
        self.init_weights()

    def init_weights(self) -> None:
        """DiT initialisation: Xavier linears, then zero the AdaLN-Zero modulations and the output."""
        if self.action_out.weight.device.type == "meta":
            return
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        for m in self.time_mlp:
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
        for blk in self.blocks:
            nn.init.zeros_(blk.adaLN_modulation[-1].weight)
            nn.init.zeros_(blk.adaLN_modulation[-1].bias)
            blk.attn.reset_backbone_projections()
        nn.init.zeros_(self.final_modulation[-1].weight)
        nn.init.zeros_(self.final_modulation[-1].bias)
        nn.init.zeros_(self.action_out.weight)
        nn.init.zeros_(self.action_out.bias)
        if self.point_embed is not None:
            nn.init.zeros_(self.point_embed.mlp[-1].weight)
            nn.init.zeros_(self.point_embed.mlp[-1].bias)
        if self.reach_embed is not None:
            nn.init.zeros_(self.reach_embed.mlp[-1].weight)
            nn.init.zeros_(self.reach_embed.mlp[-1].bias)
        for head in (self.reach_gain, self.reach_fraction):
            if head is not None:
                nn.init.zeros_(head.weight)
                nn.init.zeros_(head.bias)

    def forward(self, noisy_actions: torch.Tensor, eta: torch.Tensor, kv: BackboneOutput,
                point: torch.Tensor | None = None, reach: torch.Tensor | None = None,
                pos_scale: torch.Tensor | None = None) -> torch.Tensor:
        """Velocity (B, h, 48) for noisy actions (B, h, 48) at per-token times eta (B, h) in [0, 1];
        ``point`` (B, 2): where the hand should act (required with ``act_point.enabled``); ``reach``
        (B, 14): :func:`~services.policy.model.reach.reach_features` of it (with ``act_point.reach``);
        ``pos_scale`` (B, 6): the transform's ``action_pos_scale`` (with ``act_point.reach_fraction``)."""
        B, h, _ = noisy_actions.shape
        if kv.batch_size != B:
            raise ValueError(f"backbone batch {kv.batch_size} != action batch {B}")
        dtype = self.action_in.weight.dtype
        x = self.action_in(noisy_actions.to(dtype))
        c = self.time_mlp(sinusoidal_embedding(eta * self.time_scale, x.shape[-1]).to(dtype))
        if self.point_embed is not None:
            if point is None:
                raise ValueError("this action expert is conditioned on the act point: pass point (B, 2)")
            c = c + self.point_embed(point).to(dtype)[:, None, :]
        if self.reach_embed is not None:
            if reach is None:
                raise ValueError("this action expert is conditioned on the reach: pass reach (B, 14)")
            e = self.reach_embed(reach).to(dtype)[:, None, :]
            c, x = c + e, x + e
        rope = self.rotary(x, text_positions(kv.next_position, h))
        for blk, layer in zip(self.blocks, self.layer_map):
            x = blk(x, c, rope, kv.keys[layer], kv.values[layer], kv.key_mask)
        shift, scale = self.final_modulation(c).chunk(2, dim=-1)
        y = modulate(self.final_norm(x), shift, scale)
        v = self.action_out(y)
        if self.reach_gain is None and self.reach_fraction is None:
            return v
        if self.reach_fraction is not None and pos_scale is None:
            raise ValueError("act_point.reach_fraction needs pos_scale (B, 6): the transform's action_pos_scale")
        along = torch.zeros(B, h, 2, 3, dtype=v.dtype, device=v.device)  # per hand, added to its wrist position
        if self.reach_gain is not None:  # per-axis gains along the unit reach vector
            along = along + self.reach_gain(y).view(B, h, 2, 3) * reach_directions(reach).to(v.dtype)[:, None]
        if self.reach_fraction is not None:  # a fraction of the whole reach, in normalised action units
            r = reach_metres(reach, self.reach_scale_m).to(v.dtype) * pos_scale.to(v).view(B, 2, 3)
            along = along + self.reach_fraction(y)[..., None] * r[:, None]
        v = v.clone()
        for i, hand in enumerate(("left", "right")):
            v[..., HAND_SLICES[hand].wrist_pos] += along[:, :, i]
        return v
