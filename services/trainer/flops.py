"""Model FLOPs per training sample, from the model's own modules (works on the meta device), and MFU.

Why analytic and not a FLOP counter: the forward pass has data-dependent steps (placeholder
scatter, Qwen's rope index) that cannot run on meta tensors, and the 2B model does not fit this
CPU. The count walks the real module tree, so it follows the config: every ``nn.Linear``/``Conv3d``
weight is 2 FLOPs per multiply-add per token it is applied to; attention adds ``4 * q * kv * d``
(scores and weighted sum, full matrices as SDPA computes them). A test checks the count against
``torch.utils.flop_counter`` on the tiny model. Training counts backward as twice the forward for
everything on the gradient path (the frozen backbone still back-propagates activations to the
proprio encoder, so it costs one extra forward, not two); the DINOv3 teacher runs forward only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn


def _linear_flops_per_token(module: nn.Module | None, exclude: tuple[str, ...] = ()) -> int:
    if module is None:
        return 0
    total = 0
    for name, m in module.named_modules():
        if any(x in name for x in exclude):
            continue
        if isinstance(m, (nn.Linear, nn.Conv3d, nn.Conv2d)):
            total += 2 * m.weight.numel()
    return total


@dataclass
class FlopsModel:
    """Per-token costs of each part, measured once from a (meta-device) model."""

    cfg: Any
    vis_block: int = 0  # per patch token, all vision blocks
    vis_patch: int = 0  # patch embedding per patch
    vis_merge: int = 0  # merger + deepstack mergers per merged token
    text_layer: int = 0  # per token, all text layers
    text_kv: int = 0  # per token, k_proj + v_proj of one text layer
    read_layers: int = 0  # text layers below the highest one an expert reads (fully on the gradient path)
    ae_token: int = 0  # action expert per action token (all linears but the backbone projections)
    wm_layers: int = 0  # world model per token through its layers
    wm_extra: dict[str, int] = field(default_factory=dict)
    teacher_token: int = 0
    lm_head: int = 0
    attention: float = 1.0  # 0 leaves attention out (to compare with counters that skip SDPA)

    @classmethod
    def from_model(cls, model: nn.Module, teacher: nn.Module | None = None) -> "FlopsModel":
        cfg = model.config
        vis = model.backbone.qwen.visual
        fm = cls(cfg)
        fm.vis_block = _linear_flops_per_token(vis.blocks)
        fm.vis_patch = _linear_flops_per_token(vis.patch_embed)
        fm.vis_merge = _linear_flops_per_token(vis.merger) + _linear_flops_per_token(vis.deepstack_merger_list)
        layers = model.backbone.qwen.language_model.layers
        fm.text_layer = _linear_flops_per_token(layers)
        fm.text_kv = _linear_flops_per_token(layers[0].self_attn.k_proj) + _linear_flops_per_token(layers[0].self_attn.v_proj)
        top = max(cfg.action_expert.backbone_layers()[-1],
                  cfg.world_model.expert.backbone_layers()[-1] if cfg.world_model.enabled else 0)
        fm.read_layers = top  # layers 0..top-1 fully; layer top only through its k, v; above: forward only
        fm.ae_token = _linear_flops_per_token(model.action_expert, exclude=("backbone_k_proj", "backbone_v_proj"))
        wm = model.world_model
        if wm is not None:
            fm.wm_layers = _linear_flops_per_token(wm.layers, exclude=("backbone_k_proj", "backbone_v_proj"))
            fm.wm_extra = {"action_in": _linear_flops_per_token(wm.action_in), "motion_in": _linear_flops_per_token(wm.motion_in),
                           "upsample": _linear_flops_per_token(wm.upsample)}
        if teacher is not None:
            fm.teacher_token = _linear_flops_per_token(teacher)
        fm.lm_head = 2 * cfg.backbone.vocab_size * cfg.backbone.hidden_size
        return fm

    # -- pieces
    def vision_forward(self, n_cams: int) -> float:
        i, b = self.cfg.inputs, self.cfg.backbone
        hw = (i.image_height // b.patch_size) * (i.image_width // b.patch_size)
        groups = i.history_frames // b.temporal_patch_size
        n = groups * hw
        attn = self.attention * b.vision_depth * groups * 4 * hw * hw * b.vision_hidden_size
        return n_cams * (n * (self.vis_block + self.vis_patch) + n // b.spatial_merge_size**2 * self.vis_merge + attn)

    def text_forward(self, L: float, L2: float | None = None) -> float:
        b = self.cfg.backbone
        L2 = L * L if L2 is None else L2
        return L * self.text_layer + self.attention * b.num_hidden_layers * 4 * L2 * b.num_attention_heads * b.head_dim

    def _kv_proj(self, ex: Any, L: float) -> float:
        b = self.cfg.backbone
        return ex.num_layers * 2 * 2 * b.head_dim * b.head_dim * b.num_key_value_heads * L

    def action_expert_forward(self, L: float) -> float:
        ex, h, n = self.cfg.action_expert, self.cfg.inputs.chunk_horizon, self.cfg.flow.num_noise_samples
        attn = self.attention * ex.num_layers * 4 * h * (L + h) * ex.num_heads * ex.head_dim
        return n * (h * self.ae_token + attn + self._kv_proj(ex, L))

    def world_model_forward(self, L: float) -> float:
        wm = self.cfg.world_model
        if not wm.enabled:
            return 0.0
        ex, h, nc = wm.expert, self.cfg.inputs.chunk_horizon, len(self.cfg.inputs.cameras)
        S = nc + h + nc * wm.num_queries
        attn = self.attention * ex.num_layers * 4 * S * (L + S) * ex.num_heads * ex.head_dim
        e = self.wm_extra
        return (S * self.wm_layers + h * e["action_in"] + nc * e["motion_in"] + nc * wm.num_queries * e["upsample"]
                + attn + self._kv_proj(ex, L))

    def teacher_forward(self) -> float:
        wm = self.cfg.world_model
        if not wm.enabled or not self.teacher_token:
            return 0.0
        tc = wm.teacher_config or {}
        regs = int(tc.get("num_register_tokens", 4))
        D = int(tc.get("hidden_size", wm.teacher_hidden_size))
        depth = int(tc.get("num_hidden_layers", 24))
        N = wm.grid**2 + 1 + regs
        nc = len(self.cfg.inputs.cameras)
        return nc * (N * self.teacher_token + self.attention * depth * 4 * N * N * D)

    # -- totals
    def train_sample(self, L: float, n_cams: float, *, L2: float | None = None, backbone_frozen: bool = False) -> dict[str, float]:
        """FLOPs of one VLA training sample (forward + backward) by part; ``total`` and ``model``."""
        b = self.cfg.backbone
        vis = self.vision_forward(1) * n_cams
        txt = self.text_forward(L, L2)
        # Backward reaches the layers below the highest one the experts read, and that layer's k, v.
        per_layer = txt / b.num_hidden_layers
        on_path = per_layer * self.read_layers + L * self.text_kv
        ae = self.action_expert_forward(L)
        wm = self.world_model_forward(L)
        bb_back = 1.0 if backbone_frozen else 2.0  # frozen: activation gradients only (to the proprio MLP)
        out = {
            "vision": (1 + bb_back) * vis, "text": txt + bb_back * on_path, "action_expert": 3.0 * ae,
            "world_model": 3.0 * wm, "teacher": self.teacher_forward(),
        }
        out["model"] = out["vision"] + out["text"] + out["action_expert"] + out["world_model"]
        out["total"] = out["model"] + out["teacher"]
        return out

    def vlm_sample(self, L: float, image: bool = True) -> float:
        """FLOPs of one VLM co-training conversation of L tokens (forward + backward, LM head included)."""
        i, b = self.cfg.inputs, self.cfg.backbone
        vis = 0.0
        if image:
            hw = (i.image_height // b.patch_size) * (i.image_width // b.patch_size)
            vis = hw * (self.vis_block + self.vis_patch) + hw // b.spatial_merge_size**2 * self.vis_merge \
                + b.vision_depth * 4 * hw * hw * b.vision_hidden_size
        return 3.0 * (vis + self.text_forward(L) + L * self.lm_head)

    def batch_flops(self, batch: dict[str, torch.Tensor], vlm: dict[str, torch.Tensor] | None = None,
                    backbone_frozen: bool = False) -> tuple[float, float]:
        """(model FLOPs, total FLOPs incl. teacher) of one micro-batch, from its real lengths."""
        lens = batch["attention_mask"].sum(1).double()
        cams = batch["camera_present"].double().sum(1)
        model = total = 0.0
        for L, c in zip(lens.tolist(), cams.tolist()):
            f = self.train_sample(L, c, backbone_frozen=backbone_frozen)
            model += f["model"]
            total += f["total"]
        if vlm is not None:
            vl = vlm["attention_mask"].sum(1).tolist()
            n_img = int(vlm["image_grid_thw"].shape[0]) if "image_grid_thw" in vlm else 0
            for j, L in enumerate(vl):
                f = self.vlm_sample(L, image=j < n_img)
                model += f
                total += f
        return model, total


def flops_table(config_name: str = "egosteer-2b", prompt_tokens: int | None = None, n_cams: int = 1,
                backbone_frozen: bool = False) -> dict[str, Any]:
    """FLOPs per sample of a registered config, from a meta-device model and a typical prompt."""
    from services.policy.model import build_model, get_config

    cfg = get_config(config_name)
    model = build_model(cfg, device="meta")
    teacher = None
    if cfg.world_model.enabled:
        teacher = _meta_teacher(cfg)
    fm = FlopsModel.from_model(model, teacher)
    L = prompt_tokens or typical_prompt_tokens(cfg, n_cams)
    f = fm.train_sample(L, n_cams, backbone_frozen=backbone_frozen)
    counts = model.parameter_counts()
    return {"config": config_name, "prompt_tokens": L, "cameras": n_cams, "flops": f, "params": counts}


def _meta_teacher(cfg: Any) -> nn.Module | None:
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    wm = cfg.world_model
    tc = dict(wm.teacher_config) if wm.teacher_config else dict(  # ViT-L/16 (DINOv3 release)
        hidden_size=1024, intermediate_size=4096, num_hidden_layers=24, num_attention_heads=16, patch_size=16,
        image_size=wm.teacher_image_size, num_register_tokens=4)
    with torch.device("meta"):
        return DINOv3ViTModel(DINOv3ViTConfig(**tc))


def typical_prompt_tokens(cfg: Any, n_cams: int = 1, instruction_tokens: int = 16) -> int:
    """Prompt length of the transform's layout (video tokens, text scaffolding, proprio tokens)."""
    i, b = cfg.inputs, cfg.backbone
    groups = i.history_frames // b.temporal_patch_size
    per_group = (i.image_height // b.patch_size) * (i.image_width // b.patch_size) // b.spatial_merge_size**2
    per_cam = groups * (per_group + 2 + 6) + 24  # vision start/end, "<t seconds>", intrinsics text
    return n_cams * per_cam + i.history_frames + instruction_tokens + 20


# ---------------------------------------------------------------------- peaks and MFU
KNOWN_PEAKS = {  # dense bf16 FLOP/s per device
    "H100": 989e12, "H200": 989e12, "H800": 989e12, "A100": 312e12, "A800": 312e12, "L40S": 362e12,
}


def measure_matmul_peak(device: torch.device, dtype: torch.dtype = torch.float32, seconds: float = 1.0,
                        n: int = 1024) -> float:
    """Best sustained FLOP/s of square matmuls on this device (the MFU denominator on CPUs)."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    for _ in range(2):
        a @ b
    best = 0.0
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        for _ in range(4):
            a @ b
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        dt = time.perf_counter() - t0
        best = max(best, 4 * 2 * n**3 / dt)
    return best


def device_peak(device: torch.device, dtype: torch.dtype, override: float | None = None) -> tuple[float, str]:
    """(peak FLOP/s per device, where the number came from)."""
    if override:
        return float(override), "config"
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
        for k, v in KNOWN_PEAKS.items():
            if k in name:
                return (v if dtype == torch.bfloat16 else v / 2), f"datasheet {k}"
        return measure_matmul_peak(device, dtype), "measured"
    return measure_matmul_peak(device, dtype), "measured"
