"""Training-only world-model expert: predicts DINOv3 features of the frame t+h-1 (paper appendix C).

Four Qwen3 text layers (pre-RMSNorm, q/k-norm attention, SwiGLU) whose layer ``l`` attends jointly
to itself and to backbone layer ``7l`` (same projected joint attention as the action expert). Its
sequence: one token per camera for the relative camera motion (16 numbers through a two-layer
MLP), the h ground-truth actions, and per camera ``L_z = 144`` learned queries plus that camera's
embedding. The queries' outputs, on a 12x12 grid, are upsampled 2x2 by one linear layer to the
24x24x1024 DINOv3 ViT-L/16 map and regressed with eq. (wm_loss). It attends to the backbone, never
to the action expert, and is not run at inference.

:class:`DinoTeacher` wraps transformers' ``DINOv3ViTModel`` (tiny random config in tests, real
weights only from a local directory); it is kept out of the policy's ``state_dict``.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from services.policy.model.backbone import BackboneOutput
from services.policy.model.config import EgoSteerConfig, WorldModelConfig
from services.policy.model.layers import MLP2, ExpertRotary, JointAttention, RMSNorm, SwiGLU, text_positions


class Qwen3JointLayer(nn.Module):
    """A Qwen3 text decoder layer whose self-attention also reads one backbone layer's KV."""

    def __init__(self, hidden: int, intermediate: int, num_heads: int, head_dim: int, n_kv: int, eps: float) -> None:
        super().__init__()
        self.input_layernorm = RMSNorm(hidden, eps=eps)
        self.self_attn = JointAttention(hidden, num_heads, head_dim, n_kv, eps)
        self.post_attention_layernorm = RMSNorm(hidden, eps=eps)
        self.mlp = SwiGLU(hidden, intermediate)

    def forward(self, x, rope, bk, bv, key_mask, self_key_mask):
        x = x + self.self_attn(self.input_layernorm(x), rope, bk, bv, key_mask, self_key_mask)
        return x + self.mlp(self.post_attention_layernorm(x))


class WorldModelExpert(nn.Module):
    def __init__(self, config: EgoSteerConfig, qwen_text_config) -> None:
        super().__init__()
        wm, b = config.world_model, config.backbone
        ex = wm.expert
        self.wm = wm
        self.n_cam = len(config.inputs.cameras)
        self.layer_map = ex.backbone_layers()  # f(l) = 7l
        D = ex.hidden_size
        self.action_in = MLP2(config.inputs.action_dim, D)
        self.motion_in = MLP2(wm.motion_dim, D)
        self.queries = nn.Parameter(torch.empty(wm.num_queries, D))
        self.camera_embed = nn.Embedding(self.n_cam, D)
        self.layers = nn.ModuleList(
            Qwen3JointLayer(D, ex.intermediate_size, ex.num_heads, ex.head_dim, b.num_key_value_heads, ex.rms_norm_eps)
            for _ in range(ex.num_layers)
        )
        self.norm = RMSNorm(D, eps=ex.rms_norm_eps)
        self.upsample = nn.Linear(D, 4 * wm.teacher_hidden_size)  # 2x2 linear upsampling
        self.rotary = ExpertRotary(qwen_text_config)
        if self.queries.device.type != "meta":
            nn.init.normal_(self.queries, std=0.02)
            nn.init.normal_(self.camera_embed.weight, std=0.02)

    def _positions(self, start: torch.Tensor, n_text: int) -> torch.Tensor:
        """MRoPE ids: motion + action tokens text-like, each camera's queries as a 2-D vision grid."""
        g = self.wm.grid // 2
        parts = [text_positions(start, n_text)]
        s = start + n_text
        ii = torch.arange(g, device=start.device).repeat_interleave(g)
        jj = torch.arange(g, device=start.device).repeat(g)
        for _ in range(self.n_cam):
            t = s[:, None].expand(-1, g * g)
            parts.append(torch.stack([t, s[:, None] + ii, s[:, None] + jj]))
            s = s + g
        return torch.cat(parts, dim=-1)

    def forward(
        self,
        actions: torch.Tensor,
        camera_motion: torch.Tensor,
        kv: BackboneOutput,
        camera_valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predicted features (B, n_cam, H_v * W_v, C_DINO) from actions (B, h, 48), motion (B, n_cam, 16)."""
        B, h, _ = actions.shape
        dtype = self.queries.dtype
        Lz = self.wm.num_queries
        valid = (
            camera_valid.bool()
            if camera_valid is not None
            else torch.ones(B, self.n_cam, dtype=torch.bool, device=actions.device)
        )
        motion = self.motion_in(camera_motion.to(dtype))  # (B, n_cam, D)
        acts = self.action_in(actions.to(dtype))  # (B, h, D)
        cam = self.camera_embed.weight  # (n_cam, D)
        q = (self.queries[None, None] + cam[None, :, None]).expand(B, -1, -1, -1).reshape(B, self.n_cam * Lz, -1)
        x = torch.cat([motion, acts, q], dim=1)
        self_mask = torch.cat(
            [valid, torch.ones(B, h, dtype=torch.bool, device=x.device), valid.repeat_interleave(Lz, dim=1)], dim=1
        )
        rope = self.rotary(x, self._positions(kv.next_position, self.n_cam + h))
        for layer, bl in zip(self.layers, self.layer_map):
            x = layer(x, rope, kv.keys[bl], kv.values[bl], kv.key_mask, self_mask)
        y = self.norm(x[:, self.n_cam + h :]).reshape(B, self.n_cam, Lz, -1)
        g, C = self.wm.grid // 2, self.wm.teacher_hidden_size
        z = self.upsample(y).reshape(B, self.n_cam, g, g, 2, 2, C)
        z = z.permute(0, 1, 2, 4, 3, 5, 6).reshape(B, self.n_cam, (2 * g) ** 2, C)
        return z


def world_model_loss(
    pred: torch.Tensor, target: torch.Tensor, camera_valid: torch.Tensor | None, reduction: str = "paper"
) -> torch.Tensor:
    """Eq. (wm_loss): squared L2 over channels, averaged over grid positions (and valid cameras).

    ``reduction="mean"`` averages over channels too (a per-element MSE), for other loss scales.
    """
    err = (pred.float() - target.float()).pow(2)
    per_pos = err.sum(-1) if reduction == "paper" else err.mean(-1)  # (B, n_cam, HW)
    per_cam = per_pos.mean(-1)
    if camera_valid is None:
        return per_cam.mean()
    w = camera_valid.to(per_cam.dtype)
    return (per_cam * w).sum() / w.sum().clamp_min(1.0)


class DinoTeacher(nn.Module):
    """Frozen DINOv3 ViT giving (B, H_v * W_v, C) patch features of ImageNet-normalised images."""

    def __init__(self, vit: nn.Module) -> None:
        super().__init__()
        self.vit = vit.eval().requires_grad_(False)
        self.num_prefix = 1 + int(getattr(vit.config, "num_register_tokens", 0))

    @classmethod
    def from_config(cls, wm: WorldModelConfig) -> "DinoTeacher":
        """A randomly initialised teacher of the config's size (tests, demos)."""
        from transformers import DINOv3ViTConfig, DINOv3ViTModel

        if wm.teacher_config is None:
            raise ValueError("this config's teacher is DINOv3 ViT-L/16: use DinoTeacher.from_local_dir")
        return cls(DINOv3ViTModel(DINOv3ViTConfig(**wm.teacher_config)))

    @classmethod
    def from_local_dir(cls, directory: str | Path, wm: WorldModelConfig | None = None) -> "DinoTeacher":
        """Released DINOv3 weights (``config.json`` + ``*.safetensors``) from a local dir, never the hub."""
        from safetensors.torch import load_file
        from transformers import DINOv3ViTConfig, DINOv3ViTModel

        d = Path(directory)
        if not (d / "config.json").is_file():
            raise FileNotFoundError(f"no DINOv3 config.json in {d}")
        files = sorted(d.glob("*.safetensors"))
        if not files:
            raise FileNotFoundError(f"no *.safetensors in {d}")
        cfg = DINOv3ViTConfig(**{k: v for k, v in json.loads((d / "config.json").read_text()).items()
                                 if k not in ("architectures", "model_type", "transformers_version", "torch_dtype")})
        if wm is not None and (cfg.hidden_size != wm.teacher_hidden_size or cfg.patch_size != wm.teacher_patch_size):
            raise ValueError(f"teacher in {d} is hidden {cfg.hidden_size}/patch {cfg.patch_size}, config expects "
                             f"{wm.teacher_hidden_size}/{wm.teacher_patch_size}")
        vit = DINOv3ViTModel(cfg)
        raw: dict[str, torch.Tensor] = {}
        for f in files:
            raw.update(load_file(str(f)))
        expected = set(vit.state_dict())
        state = {}
        for k, v in raw.items():
            # released files name the blocks ``layer.N``; transformers 5 nests them as ``model.layer.N``
            for name in (k, f"model.{k}", k.removeprefix("model.")):
                if name in expected:
                    state[name] = v
                    break
        missing = sorted(expected - set(state))
        if missing:
            raise KeyError(f"{d} lacks {len(missing)} DINOv3 tensors, e.g. {missing[:3]}")
        vit.load_state_dict(state, strict=True)
        return cls(vit)

    @torch.no_grad()
    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        p = next(self.vit.parameters())
        out = self.vit(pixel_values=pixel_values.to(p.device, p.dtype)).last_hidden_state
        return out[:, self.num_prefix :]

    def train(self, mode: bool = True) -> "DinoTeacher":  # the teacher always stays in eval mode
        return super().train(False)
