"""Distributed training: torchrun environment, the HSDP mesh, FSDP2, activation checkpointing, compile.

Paper section 5: HSDP with mixed precision, ``torch.compile`` for kernel fusion, FlexAttention. The
mesh is 2-D ``(replicate, shard)``: parameters are sharded within a group of ``shard_size`` ranks
(one node by default, where the interconnect is fast) and replicated across groups; gradients are
reduce-scattered within and all-reduced across. ``fully_shard`` wraps each sharding unit
(backbone text layers and vision blocks, expert blocks, world-model layers) and then the root.

Two things the model package does not do for a sharded run, done here by patching instances (the
module tree, and therefore the state-dict names, stay exactly those of the checkpoint format):

- The backbone's text layers hand their keys/values to the experts through a KV cache, a side
  channel FSDP cannot see: backward would reach a layer's ``k_proj``/``v_proj`` before the layer's
  pre-backward hook has all-gathered its parameters. Each text layer's ``forward`` is made to return
  ``(hidden, k, v)`` to FSDP (which then hooks all three) and a forward hook registered after
  ``fully_shard`` writes k, v into the cache and hands only ``hidden`` on to the next layer.
- Activation checkpointing: transformers' own gradient checkpointing turns the cache off, which would
  lose the keys/values; the same patch recomputes the layer in backward and returns k, v as outputs
  of the checkpointed region instead. Other units are wrapped with non-reentrant checkpointing.

FlexAttention (opt-in) replaces the SDPA call of the experts' joint attention with a compiled
``flex_attention`` over a key-padding block mask (same result, fused kernel on GPU).
"""

from __future__ import annotations

import datetime
import logging
import os
from dataclasses import dataclass
from typing import Any, Callable

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.checkpoint import checkpoint

log = logging.getLogger("egosteer.trainer")


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1
    device: torch.device = torch.device("cpu")
    distributed: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("parallel.device is cuda but no GPU is visible")
        return torch.device("cuda", local_rank)
    return torch.device(name)


def init_distributed(device: str = "auto", backend: str | None = None, timeout_s: float = 1800.0) -> DistInfo:
    """Read torchrun's environment; a plain ``python`` run is a world of one with no process group."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    dev = resolve_device(device, local_rank)
    info = DistInfo(rank, world, local_rank, local_world, dev, world > 1)
    if world > 1 and not dist.is_initialized():
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        be = backend or ("nccl" if dev.type == "cuda" else "gloo")
        dist.init_process_group(be, timeout=datetime.timedelta(seconds=timeout_s),
                                device_id=dev if dev.type == "cuda" else None)
    return info


def build_mesh(info: DistInfo, shard_size: int | None):
    """The 2-D (replicate, shard) mesh; None for a single process."""
    if not info.distributed:
        return None
    from torch.distributed.device_mesh import init_device_mesh

    shard = shard_size or info.local_world
    if info.world % shard:
        raise ValueError(f"world size {info.world} is not a multiple of parallel.shard_size {shard}")
    return init_device_mesh(info.device.type, (info.world // shard, shard), mesh_dim_names=("replicate", "shard"))


def sharding_units(model: nn.Module) -> dict[str, list[nn.Module]]:
    """The FSDP units of services/policy/README.md, by kind."""
    out = {
        "text": list(model.backbone.qwen.language_model.layers),
        "vision": list(model.backbone.qwen.visual.blocks),
        "action_expert": list(model.action_expert.blocks),
        "world_model": list(model.world_model.layers) if model.world_model is not None else [],
    }
    return out


# ---------------------------------------------------------------------- text layers: KV as outputs
class _KVCapture:
    """Stands in for the DynamicCache inside one text layer: keeps the layer's keys and values."""

    def __init__(self) -> None:
        self.k: torch.Tensor | None = None
        self.v: torch.Tensor | None = None

    def update(self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int, *args: Any, **kwargs: Any):
        self.k, self.v = key_states, value_states
        return key_states, value_states


def patch_text_layer(layer: nn.Module, activation_checkpointing: bool) -> Callable:
    """Make ``layer.forward`` return (hidden, k, v); returns the forward hook that restores the contract."""
    orig = layer.forward
    idx = layer.self_attn.layer_idx

    def run(hidden_states, cos, sin, kwargs):
        cap = _KVCapture()
        out = orig(hidden_states, position_embeddings=(cos, sin), cache=cap, use_cache=True, **kwargs)
        return out, cap.k.contiguous(), cap.v.contiguous()

    def forward(hidden_states, *args, position_embeddings=None, cache=None, use_cache=None, **kwargs):
        if args:
            raise TypeError("patched text layer expects keyword arguments after hidden_states")
        cos, sin = position_embeddings
        if activation_checkpointing and layer.training and torch.is_grad_enabled():
            return checkpoint(run, hidden_states, cos, sin, kwargs, use_reentrant=False)
        return run(hidden_states, cos, sin, kwargs)

    layer.forward = forward

    def hook(module, args, kwargs, output):
        out, k, v = output
        cache = kwargs.get("cache")
        if cache is not None:
            cache.update(k, v, idx)
        return out

    return hook


def checkpoint_module(module: nn.Module) -> None:
    """Non-reentrant activation checkpointing of ``module.forward`` (module hooks stay outside)."""
    orig = module.forward

    def forward(*args, **kwargs):
        if module.training and torch.is_grad_enabled():
            return checkpoint(orig, *args, use_reentrant=False, **kwargs)
        return orig(*args, **kwargs)

    module.forward = forward


# ---------------------------------------------------------------------- FlexAttention
def enable_flex_attention(model: nn.Module) -> int:
    """Route every expert JointAttention through compiled FlexAttention; returns how many."""
    from torch.nn.attention.flex_attention import create_block_mask, flex_attention

    from services.policy.model.layers import JointAttention

    flex = torch.compile(flex_attention, dynamic=True)

    def attend(q: torch.Tensor, keys: torch.Tensor, values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        valid = valid.bool()

        def mask_mod(b, h, q_idx, kv_idx):
            return valid[b, kv_idx]

        bm = create_block_mask(mask_mod, q.shape[0], None, q.shape[2], keys.shape[2], device=q.device)
        return flex(q, keys, values, block_mask=bm)

    n = 0
    for mod in model.modules():
        if isinstance(mod, JointAttention):
            mod.attend = attend  # same projections as the model; only the kernel changes
            n += 1
    return n


# ---------------------------------------------------------------------- the whole recipe
def precision_dtype(precision: str, device: torch.device) -> torch.dtype:
    if precision == "auto":
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    return torch.bfloat16 if precision == "bf16" else torch.float32


def parallelize(model: nn.Module, info: DistInfo, mesh: Any, *, precision: torch.dtype,
                activation_checkpointing: bool, compile: bool, flex_attention: bool) -> nn.Module:
    """Apply (in this order) KV patches + checkpointing, FlexAttention, compile, then FSDP2."""
    units = sharding_units(model)
    sharded = mesh is not None
    text_hooks: list[tuple[nn.Module, Callable]] = []
    if sharded or activation_checkpointing or compile:  # compile: keep the DynamicCache out of the graph
        for layer in units["text"]:
            text_hooks.append((layer, patch_text_layer(layer, activation_checkpointing)))
    if not sharded:  # a single process: the hooks can go on now
        for layer, h in text_hooks:
            layer.register_forward_hook(h, with_kwargs=True)
    if activation_checkpointing:
        for kind in ("vision", "action_expert", "world_model"):
            for m in units[kind]:
                checkpoint_module(m)
    if flex_attention:
        n = enable_flex_attention(model)
        log.info("FlexAttention on %d joint-attention modules", n)
    if compile:
        # Each layer's forward is its own closure: dynamo keeps one cache entry per layer (and per
        # dynamic-shape generalisation), so the limit must cover the deepest stack of one kind.
        import torch._dynamo as dynamo  # (a bare "import torch._dynamo" would make torch local here)

        deepest = max(len(v) for v in units.values())
        dynamo.config.recompile_limit = max(dynamo.config.recompile_limit, 2 * deepest + 8)
        for kind in ("text", "vision", "action_expert", "world_model"):
            for m in units[kind]:
                m.forward = torch.compile(m.forward)
    if sharded:
        from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard, register_fsdp_forward_method

        mp = MixedPrecisionPolicy(param_dtype=precision, reduce_dtype=torch.float32)
        for kind in ("vision", "text", "action_expert", "world_model"):
            for m in units[kind]:
                fully_shard(m, mesh=mesh, mp_policy=mp)
        fully_shard(model, mesh=mesh, mp_policy=mp)
        for layer, h in text_hooks:  # after fully_shard: runs after FSDP's post-forward hook
            layer.register_forward_hook(h, with_kwargs=True)
        for method in ("compute_loss", "vlm_losses", "encode"):  # vlm_loss goes through vlm_losses
            register_fsdp_forward_method(model, method)
    return model


def all_reduce_mean(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    if info.distributed:
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
        values = values / info.world
    return values


def barrier(info: DistInfo) -> None:
    if info.distributed:
        dist.barrier()


def broadcast_object(obj: Any, info: DistInfo) -> Any:
    if not info.distributed:
        return obj
    box = [obj if info.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def shutdown(info: DistInfo) -> None:
    if info.distributed and dist.is_initialized():
        dist.destroy_process_group()
