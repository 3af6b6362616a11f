"""The Qwen3-VL backbone: video history, intrinsics and instruction as text, proprio as tokens.

Inputs come from :class:`~services.policy.model.preprocess.EgoSteerTransform`, which lays out the
prompt with placeholder tokens (``<|video_pad|>`` for each merged visual token, ``<|proprio_pad|>``
for each proprio frame) the way Qwen's own processor does. Here the placeholders are replaced by
the vision tower's output and by the proprio MLP's tokens, MRoPE positions come from Qwen3-VL's own
``get_rope_index``, and one causal pass fills a KV cache whose per-layer keys and values
(:class:`BackboneOutput`) are what the experts attend to.

Why we drive ``Qwen3VLModel``'s parts instead of calling its ``forward``: the proprio tokens are
continuous embeddings that its forward cannot place, and the experts need the cache, not logits.
The module tree stays exactly Qwen3-VL's (``qwen.visual``, ``qwen.language_model``), so released
weights load by name (:func:`load_qwen_weights`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from transformers import Qwen3VLModel
from transformers.cache_utils import DynamicCache

from services.policy.model.config import EgoSteerConfig
from services.policy.model.layers import MLP2


@dataclass
class BackboneOutput:
    """Per-layer KV cache of one backbone pass, plus what experts need to place their tokens."""

    keys: list[torch.Tensor]  # per layer (B, H_kv, L, d), after k-norm and MRoPE
    values: list[torch.Tensor]  # per layer (B, H_kv, L, d)
    key_mask: torch.Tensor  # (B, L) bool: True for real tokens, False for padding
    next_position: torch.Tensor  # (B,) long: first free MRoPE position after the prompt
    hidden_states: torch.Tensor | None = None  # (B, L, D) final normed hidden states

    @property
    def batch_size(self) -> int:
        return self.key_mask.shape[0]

    def repeat_interleave(self, n: int) -> "BackboneOutput":
        """Each sample repeated n times (several noise draws share one backbone pass)."""
        if n == 1:
            return self
        r = lambda t: t.repeat_interleave(n, dim=0)  # noqa: E731
        return BackboneOutput(
            keys=[None if k is None else r(k) for k in self.keys],  # None: a layer no expert reads
            values=[None if v is None else r(v) for v in self.values],
            key_mask=r(self.key_mask),
            next_position=r(self.next_position),
            hidden_states=None,
        )


class EgoSteerBackbone(nn.Module):
    def __init__(self, config: EgoSteerConfig) -> None:
        super().__init__()
        self.config = config
        b = config.backbone
        self.qwen = Qwen3VLModel(b.qwen_config())
        # The proprio history: one token per history frame from a two-layer MLP; a learned mask
        # token replaces a frame with p = 0.75 in training against proprio shortcut learning.
        self.proprio_encoder = MLP2(config.inputs.action_dim, b.hidden_size)
        self.proprio_mask_token = nn.Parameter(torch.empty(b.hidden_size))
        if self.proprio_mask_token.device.type != "meta":
            nn.init.normal_(self.proprio_mask_token, std=0.02)
        self.point_head = PointerHead(b.hidden_size, b.point_head_dim) if b.point_head_dim > 0 else None
        i = config.inputs
        self.grid_thw = (
            i.history_frames // b.temporal_patch_size,
            i.image_height // b.patch_size,
            i.image_width // b.patch_size,
        )

    # ------------------------------------------------------------------ helpers
    @property
    def text_config(self):
        return self.qwen.config.text_config

    @property
    def embed_tokens(self) -> nn.Embedding:
        return self.qwen.language_model.embed_tokens

    def vlm_logits(self, hidden_states: torch.Tensor) -> torch.Tensor:
        """Next-token logits with the tied embedding (Qwen3-VL-2B ties input and output embeddings)."""
        return F.linear(hidden_states, self.embed_tokens.weight)

    def embed_proprio(
        self, proprio: torch.Tensor, proprio_valid: torch.Tensor | None, generator: torch.Generator | None
    ) -> torch.Tensor:
        """(B, k, 48) normalised states -> (B, k, D); masked frames become the learned mask token."""
        tokens = self.proprio_encoder(proprio.to(self.proprio_mask_token.dtype))
        keep = torch.ones(proprio.shape[:2], dtype=torch.bool, device=proprio.device)
        if proprio_valid is not None:
            keep &= proprio_valid.bool()
        p = self.config.backbone.proprio_mask_p
        if p >= 1.0:  # the state never reaches the backbone, in training or at inference
            keep = torch.zeros_like(keep)
        elif self.training and p > 0:
            u = torch.rand(proprio.shape[:2], device=proprio.device, generator=generator)
            keep &= u >= p
        return torch.where(keep[..., None], tokens, self.proprio_mask_token.to(tokens.dtype))

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor,
        mm_token_type_ids: torch.Tensor,
        pixel_values: torch.Tensor,
        camera_present: torch.Tensor,
        proprio: torch.Tensor,
        proprio_valid: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        return_hidden: bool = False,
    ) -> BackboneOutput:
        """One causal pass; see :class:`EgoSteerTransform` for the layout of the inputs.

        input_ids, attention_mask, mm_token_type_ids: (B, L); pixel_values: (B, n_cam, P, C*t*p*p)
        patches in Qwen's order; camera_present: (B, n_cam) bool (absent or dropped cameras have no
        placeholder tokens); proprio: (B, k, 48).
        """
        b = self.config.backbone
        B = input_ids.shape[0]
        present = camera_present.bool()
        n_videos = int(present.sum())
        if n_videos == 0:
            raise ValueError("every batch needs at least one camera")
        embeds = self.embed_tokens(input_ids)

        # Vision tower over every present camera's history, in (sample, camera) order, which is
        # the order their placeholder groups appear in the flattened batch.
        pix = pixel_values[present].reshape(-1, pixel_values.shape[-1])
        grid = torch.tensor([self.grid_thw], device=input_ids.device, dtype=torch.long).expand(n_videos, 3)
        vis = self.qwen.visual(pix.to(self.qwen.visual.dtype), grid_thw=grid, return_dict=True)
        video_embeds = vis.pooler_output.to(embeds.dtype)
        video_mask = input_ids == b.video_token_id
        if int(video_mask.sum()) != video_embeds.shape[0]:
            raise ValueError(
                f"{int(video_mask.sum())} video placeholders but {video_embeds.shape[0]} visual tokens"
            )
        embeds = embeds.masked_scatter(video_mask[..., None], video_embeds)

        proprio_mask = input_ids == b.proprio_token_id
        ptoks = self.embed_proprio(proprio, proprio_valid, generator).to(embeds.dtype)
        if int(proprio_mask.sum()) != ptoks.shape[0] * ptoks.shape[1]:
            raise ValueError(f"{int(proprio_mask.sum())} proprio placeholders for {tuple(ptoks.shape[:2])}")
        embeds = embeds.masked_scatter(proprio_mask[..., None], ptoks.reshape(-1, ptoks.shape[-1]))

        position_ids, _ = self.qwen.get_rope_index(
            input_ids,
            mm_token_type_ids=mm_token_type_ids.int(),
            video_grid_thw=grid.clone(),
            attention_mask=attention_mask,
        )
        self.qwen.rope_deltas = None  # never carry rope state from one call to the next
        key_mask = attention_mask.bool()
        next_position = position_ids.masked_fill(~key_mask[None], -1).amax(dim=(0, 2)) + 1

        cache = DynamicCache(config=self.text_config)
        out = self.qwen.language_model(
            inputs_embeds=embeds,
            attention_mask=attention_mask,
            position_ids=position_ids,
            cache=cache,
            use_cache=True,
            visual_pos_masks=video_mask,
            deepstack_visual_embeds=[d.to(embeds.dtype) for d in vis.deepstack_features],
        )
        keys = [layer.keys for layer in cache.layers]
        values = [layer.values for layer in cache.layers]
        if len(keys) != b.num_hidden_layers or keys[0].shape[0] != B:
            raise RuntimeError("unexpected KV cache layout from the backbone")
        return BackboneOutput(
            keys=keys,
            values=values,
            key_mask=key_mask,
            next_position=next_position,
            hidden_states=out.last_hidden_state if return_hidden else None,
        )

    def vlm_losses(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor,
        labels: torch.Tensor,
        pixel_values: torch.Tensor | None = None,
        image_grid_thw: torch.Tensor | None = None,
        mm_token_type_ids: torch.Tensor | None = None,
        point_index: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(next-token loss, pointer loss or None) from one pass over VLM co-training samples.

        The next-token loss is autoregressive over the answers (labels -100 where ignored).
        These are plain Qwen3-VL conversations (single images), so Qwen3VLModel's own forward runs.
        ``point_index`` (N, 3) rows ``(sample, query position, image token)`` come from answers that are
        points (:class:`~services.trainer.vlm.VLMEncoder`); the pointer loss is the cross-entropy of the
        head's choice among that sample's image tokens. Why a head as well as the text answer: decoding
        "(x, y)" digit by digit is a hard way for a tower trained from scratch to learn *where*; picking
        the token is the same attention the action expert does, with a dense gradient into the tokens.
        """
        out = self.qwen(
            input_ids=input_ids,
            attention_mask=attention_mask,
            pixel_values=pixel_values,
            image_grid_thw=image_grid_thw,
            mm_token_type_ids=mm_token_type_ids,
            use_cache=False,
        )
        self.qwen.rope_deltas = None
        h = out.last_hidden_state
        logits = self.vlm_logits(h[:, :-1]).float()
        text = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels[:, 1:].reshape(-1), ignore_index=-100)
        if self.point_head is None or point_index is None or point_index.numel() == 0:
            return text, None
        scores, targets = self.point_scores(h, input_ids, point_index)
        if not bool((targets >= 0).any()):
            return text, None
        return text, F.cross_entropy(scores, targets, ignore_index=-1)

    def point_scores(self, hidden: torch.Tensor, input_ids: torch.Tensor,
                     point_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, T) head scores over each query's sample's image tokens (-inf past its count), (N,) targets."""
        if self.point_head is None:
            raise ValueError("this backbone has no pointer head (backbone.point_head_dim is 0)")
        is_img = input_ids == self.config.backbone.image_token_id
        counts = is_img.sum(1)
        T = int(counts.max())
        # (B, T) positions of each sample's image tokens, padded with 0
        order = torch.argsort((~is_img).to(torch.int8), dim=1, stable=True)[:, :T]
        valid = torch.arange(T, device=input_ids.device)[None] < counts[:, None]
        s, q, tgt = point_index.unbind(1)
        keys = hidden[s[:, None], order[s]]  # (N, T, D)
        scores = self.point_head(hidden[s, q], keys).float()
        scores = scores.masked_fill(~valid[s], float("-inf"))
        return scores, torch.where(tgt < counts[s], tgt, torch.full_like(tgt, -1))


class PointerHead(nn.Module):
    """Scaled dot product of a projected query state and projected image-token states."""

    def __init__(self, hidden: int, dim: int) -> None:
        super().__init__()
        self.query = nn.Linear(hidden, dim)
        self.key = nn.Linear(hidden, dim)
        self.scale = dim**-0.5

    def forward(self, query: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
        """query (N, D), keys (N, T, D) -> scores (N, T)."""
        return torch.einsum("nd,ntd->nt", self.query(query), self.key(keys)) * self.scale


# ---------------------------------------------------------------------- pretrained weights
_QWEN_PREFIXES = (("model.visual.", "visual."), ("model.language_model.", "language_model."))


def load_qwen_weights(backbone: EgoSteerBackbone, local_dir: str | Path) -> list[str]:
    """Load a released Qwen3-VL checkpoint (``config.json`` + ``*.safetensors``) from a local dir.

    Only local files are read. Checks that the sizes in its ``config.json`` match the backbone config,
    and that every backbone tensor is present with the right shape. Returns the ignored keys (e.g. an
    untied ``lm_head``). Works on a meta-device backbone (tensors are assigned, not copied).
    """
    from safetensors import safe_open

    d = Path(local_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"Qwen3-VL weights dir {d} does not exist (weights load only from local dirs)")
    cfg_path = d / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{cfg_path} missing")
    released = json.loads(cfg_path.read_text())
    text = released.get("text_config", {})
    ours = backbone.config.backbone
    for key, mine in (
        ("hidden_size", ours.hidden_size),
        ("num_hidden_layers", ours.num_hidden_layers),
        ("num_key_value_heads", ours.num_key_value_heads),
        ("head_dim", ours.head_dim),
        ("intermediate_size", ours.intermediate_size),
    ):
        if key in text and text[key] != mine:
            raise ValueError(f"{cfg_path}: text_config.{key}={text[key]} but config has {mine}")
    files = sorted(d.glob("*.safetensors"))
    if not files:
        raise FileNotFoundError(f"no *.safetensors in {d}")
    state: dict[str, torch.Tensor] = {}
    ignored: list[str] = []
    for f in files:
        with safe_open(str(f), framework="pt") as fh:
            for k in fh.keys():
                for src, dst in _QWEN_PREFIXES:
                    if k.startswith(src):
                        state[dst + k[len(src):]] = fh.get_tensor(k)
                        break
                else:
                    ignored.append(k)
    expected = backbone.qwen.state_dict()
    missing = sorted(set(expected) - set(state))
    if missing:
        raise KeyError(f"{d} lacks {len(missing)} backbone tensors, e.g. {missing[:3]}")
    for k, t in expected.items():
        if tuple(t.shape) != tuple(state[k].shape):
            raise ValueError(f"{k}: checkpoint shape {tuple(state[k].shape)} != model {tuple(t.shape)}")
    extra = sorted(set(state) - set(expected))
    backbone.qwen.load_state_dict({k: state[k] for k in expected}, strict=True, assign=True)
    return ignored + extra
