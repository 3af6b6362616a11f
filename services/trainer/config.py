"""Training configuration: plain dataclasses, read from YAML, with the paper's recipes as defaults.

Why dataclasses and a strict reader: a run is described by one file that is copied into every
checkpoint, and a typo in it (``lr: {backbon: ...}``) must fail before any GPU hour is spent, not be
silently ignored. Merge order: recipe defaults (:data:`RECIPES`) <- YAML file <- command-line
``--set key.sub=value`` overrides. Paths are checked by :func:`validate_paths` before training
starts (a missing shard, checkpoint or VLM directory is refused with a message naming it).

Paper numbers (appendix "Experimental Details", table ``tab:training-config``):

============================  ====================  ====================
                              pre-training          post-training
============================  ====================  ====================
lr backbone / AE / WM         1e-4 / 3e-4 / 3e-4    1e-5 / 3e-5 / 3e-5
backbone frozen               first 5000 steps      0
warm-up                       2000 (experts; the    2000
                              backbone 2000 after
                              it is unfrozen)
RTC delay d                   0                     U{0..5}
global batch                  4608 (accum 2)        384 (accum 1)
============================  ====================  ====================
"""

from __future__ import annotations

import copy
import dataclasses
import glob
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

RecipeName = Literal["pretrain", "posttrain", "dagger"]
GROUPS = ("backbone", "action_expert", "world_model")


class ConfigError(ValueError):
    """A configuration that cannot run (unknown key, bad value, missing path); raised before training."""


@dataclass
class DatasetConfig:
    """One data source of the mixture; its sampling weight is ``weight * sqrt(frames)``."""

    name: str = "data"
    shards: list[str] = field(default_factory=list)  # paths, globs, or "@file" listing one per line
    weight: float = 1.0  # the paper's quality score w_i in [1, 10]
    segments: Literal["all", "intervention"] = "all"  # "intervention": only DAgger correction frames
    tasks: list[str] = field(default_factory=list)  # only episodes of these tasks (meta source.task); [] = all
    #: False: every chunk step of this dataset is masked out of L_CFM, so it trains the pointer (and
    #: the VLM heads) only. Why: the first seconds of many new scenes teach the pointer where the named
    #: object is, but as action data those barely-moving openings cost the tasks that worked (session
    #: 18: 31 -> 16/120). Measured in session 19: pointer-only they lift the pointer on new scenes
    #: (53 -> 70 % of cells) and still cost as much in closed loop (15/120)
    action_loss: bool = True


@dataclass
class DataConfig:
    datasets: list[DatasetConfig] = field(default_factory=list)
    buffer_size: int = 16384  # mixture shuffle buffer per rank (split over its streams)
    window: int = 64  # per-dataset sliding-window cache, per stream (the mixture buffer does the big shuffle)
    keep_prob: float = 0.2  # random retention of each candidate frame
    streams: int = 2  # independent data streams per rank (round-robin); a multiple of num_workers
    num_workers: int = 2  # DataLoader worker processes (0 = in the training process)
    prefetch_factor: int = 4
    mp_context: str | None = None  # None: forkserver (fork after OpenMP or CUDA init can deadlock)
    partition_shards: bool = True  # give each global stream its own shards when there are enough
    norm_stats: str = "compute"  # "compute" | "checkpoint" | path to a norm_stats.json
    norm_stats_samples: int = 4096  # random (episode, t) draws for the percentiles
    index_cache: str | None = None  # where shard indexes are cached (default: run_dir/index)
    # "dataset": each dataset's share is weight * sqrt(frames) (the paper). "task": every task gets the
    # same share, split inside the task over the datasets that have it by weight * sqrt(frames), so
    # adding DAgger segments for some tasks does not starve the others (see services/trainer/data.py).
    # "base": every task keeps the share it has in the first dataset alone (the demonstrations), and
    # the other datasets split it inside the task the same way.
    balance: Literal["dataset", "task", "base"] = "dataset"


@dataclass
class VLMConfig:
    """VLM co-training (image, question, answer conversations); off when ``path`` is None."""

    path: str | None = None  # directory with data.jsonl (+ images), see services/trainer/vlm.py
    batch_size: int = 2  # conversations per micro-batch
    max_tokens: int = 512  # longer conversations are skipped (counted)
    max_pixels: int | None = None  # None: the model's image_height * image_width
    loss_weight: float | None = None  # None: model config vlm_loss_weight (0.05)
    # weight of the pointer loss on point answers (needs model.overrides backbone.point_head_dim > 0)
    point_loss_weight: float = 0.0


@dataclass
class ModelConfig:
    name: str = "egosteer-tiny"  # registered config used when no init checkpoint is given
    overrides: dict[str, Any] = field(default_factory=dict)  # nested EgoSteerConfig fields


@dataclass
class InitConfig:
    checkpoint: str | None = None  # policy checkpoint dir (save_checkpoint layout) to start from
    backbone_weights: str | None = None  # local Qwen3-VL dir (pre-training from released weights)
    tokenizer: str | None = None  # local tokenizer.json (2B); tiny configs train theirs locally
    teacher: str = "random"  # "random" (tiny config) or a local DINOv3 dir


@dataclass
class OptimConfig:
    steps: int = 1000
    batch_size: int = 8  # global batch (all ranks, all accumulation micro-batches)
    grad_accum: int = 1
    lr: dict[str, float] = field(default_factory=lambda: {"backbone": 1e-5, "action_expert": 3e-5, "world_model": 3e-5})
    warmup_steps: int = 2000  # experts (and the backbone when it is never frozen)
    freeze_backbone_steps: int = 0
    backbone_warmup_steps: int = 2000  # after the backbone is unfrozen
    decay: Literal["constant", "cosine"] = "constant"
    min_lr_ratio: float = 0.1  # cosine floor
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    clip_grad_norm: float = 1.0
    ema_decay: float | None = None  # export an EMA of the weights as the policy (e.g. 0.999); None: off


@dataclass
class ParallelConfig:
    shard_size: int | None = None  # HSDP shard group size (None: GPUs per node); replicate = world / shard
    precision: Literal["auto", "bf16", "fp32"] = "auto"  # auto: bf16 on CUDA, fp32 on CPU
    activation_checkpointing: bool = False
    compile: bool = False  # torch.compile each sharding unit (opt-in: minutes to compile)
    flex_attention: bool = False  # FlexAttention for the experts' joint attention (opt-in)
    gc_interval: int = 100  # gc.disable() and a gen-1 collection every N steps (0 = Python's default gc)
    cpu_threads: int | None = None  # torch.set_num_threads in the trainer process
    backend: str | None = None  # None: nccl on CUDA, gloo on CPU
    device: str = "auto"  # auto | cpu | cuda


@dataclass
class CheckpointConfig:
    every: int = 1000
    keep: int = 3
    resume: bool = True  # continue from run_dir/checkpoints/latest when present


@dataclass
class LogConfig:
    every: int = 10
    progress: bool = True
    jsonl: bool = True  # run_dir/metrics.jsonl
    bus_connect: str | None = None  # e.g. tcp/127.0.0.1:7447: publish TrainerMetrics over Zenoh
    bus_robot_id: str | None = None
    peak_flops: float | None = None  # per device; None: measured (CPU) or known (GPU)
    batch_digest: bool = False  # log a hash of every batch (resume tests)


@dataclass
class TrainConfig:
    recipe: RecipeName = "posttrain"
    run_dir: str = "runs/train"
    seed: int = 0
    model: ModelConfig = field(default_factory=ModelConfig)
    init: InitConfig = field(default_factory=InitConfig)
    data: DataConfig = field(default_factory=DataConfig)
    vlm: VLMConfig = field(default_factory=VLMConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    parallel: ParallelConfig = field(default_factory=ParallelConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    log: LogConfig = field(default_factory=LogConfig)

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(_plain(self.to_dict()), sort_keys=False)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        return _build(cls, d, "").validate()

    def validate(self) -> "TrainConfig":
        """Value checks that need no file system (see :func:`validate_paths` for paths)."""
        o, dt, p = self.optim, self.data, self.parallel
        if o.steps < 1:
            raise ConfigError("optim.steps must be >= 1")
        if o.batch_size < 1 or o.grad_accum < 1:
            raise ConfigError("optim.batch_size and optim.grad_accum must be >= 1")
        if o.batch_size % o.grad_accum:
            raise ConfigError(f"optim.batch_size {o.batch_size} is not a multiple of grad_accum {o.grad_accum}")
        missing = set(GROUPS) - set(o.lr)
        extra = set(o.lr) - set(GROUPS)
        if missing or extra:
            raise ConfigError(f"optim.lr needs exactly {list(GROUPS)} (missing {sorted(missing)}, unknown {sorted(extra)})")
        if any(v < 0 for v in o.lr.values()):
            raise ConfigError("learning rates must be >= 0")
        for k in ("warmup_steps", "freeze_backbone_steps", "backbone_warmup_steps"):
            if getattr(o, k) < 0:
                raise ConfigError(f"optim.{k} must be >= 0")
        if o.ema_decay is not None and not 0 <= o.ema_decay < 1:
            raise ConfigError(f"optim.ema_decay must be in [0, 1) or null, not {o.ema_decay}")
        if not 0 < dt.keep_prob <= 1:
            raise ConfigError("data.keep_prob must be in (0, 1]")
        if dt.streams < 1 or dt.num_workers < 0:
            raise ConfigError("data.streams must be >= 1 and data.num_workers >= 0")
        if dt.num_workers and dt.streams % dt.num_workers:
            raise ConfigError(f"data.streams {dt.streams} must be a multiple of data.num_workers {dt.num_workers}")
        if dt.buffer_size < dt.streams:
            raise ConfigError("data.buffer_size must be at least data.streams")
        if dt.window < 1:
            raise ConfigError("data.window must be >= 1")
        if not dt.datasets:
            raise ConfigError("data.datasets is empty: name at least one dataset with shards")
        names = [d.name for d in dt.datasets]
        if len(set(names)) != len(names):
            raise ConfigError(f"dataset names must be unique: {names}")
        for d in dt.datasets:
            if not d.shards:
                raise ConfigError(f"dataset {d.name!r} lists no shards")
            if not d.weight > 0:
                raise ConfigError(f"dataset {d.name!r}: weight must be > 0 (the paper uses 1..10)")
            if d.segments not in ("all", "intervention"):
                raise ConfigError(f"dataset {d.name!r}: segments must be 'all' or 'intervention'")
            if not isinstance(d.tasks, list) or not all(isinstance(t, str) and t for t in d.tasks):
                raise ConfigError(f"dataset {d.name!r}: tasks must be a list of task names")
            if not isinstance(d.action_loss, bool):
                raise ConfigError(f"dataset {d.name!r}: action_loss must be true or false")
        if not any(d.action_loss for d in dt.datasets):
            raise ConfigError("every dataset has action_loss: false: nothing would train the actions")
        if dt.balance not in ("dataset", "task", "base"):
            raise ConfigError(f"data.balance must be 'dataset', 'task' or 'base', not {dt.balance!r}")
        if self.recipe not in ("pretrain", "posttrain", "dagger"):
            raise ConfigError(f"recipe must be pretrain, posttrain or dagger, not {self.recipe!r}")
        if self.recipe == "dagger" and not self.init.checkpoint:
            raise ConfigError("the dagger recipe refines a post-trained policy: set init.checkpoint")
        if p.precision not in ("auto", "bf16", "fp32"):
            raise ConfigError("parallel.precision must be auto, bf16 or fp32")
        if p.shard_size is not None and p.shard_size < 1:
            raise ConfigError("parallel.shard_size must be >= 1")
        if self.checkpoint.every < 1 or self.checkpoint.keep < 1:
            raise ConfigError("checkpoint.every and checkpoint.keep must be >= 1")
        if self.log.every < 1:
            raise ConfigError("log.every must be >= 1")
        if dt.norm_stats not in ("compute", "checkpoint") and not dt.norm_stats.endswith(".json"):
            raise ConfigError("data.norm_stats must be 'compute', 'checkpoint' or a path to a .json file")
        if dt.norm_stats == "checkpoint" and not self.init.checkpoint:
            raise ConfigError("data.norm_stats: checkpoint needs init.checkpoint")
        if self.vlm.batch_size < 0:
            raise ConfigError("vlm.batch_size must be >= 0")
        if self.vlm.point_loss_weight < 0:
            raise ConfigError("vlm.point_loss_weight must be >= 0")
        return self


# ---------------------------------------------------------------------- recipes
#: The paper's settings per stage (table tab:training-config). Batch size and steps are left to the
#: config file: they depend on the cluster (4608 on 128 GPUs in the paper).
RECIPES: dict[str, dict[str, Any]] = {
    "pretrain": {
        "optim": {
            "lr": {"backbone": 1e-4, "action_expert": 3e-4, "world_model": 3e-4},
            "freeze_backbone_steps": 5000,
            "warmup_steps": 2000,
            "backbone_warmup_steps": 2000,
        },
        "model": {"overrides": {"flow": {"train_max_delay": 0}}},
        "data": {"norm_stats": "compute"},
    },
    "posttrain": {
        "optim": {
            "lr": {"backbone": 1e-5, "action_expert": 3e-5, "world_model": 3e-5},
            "freeze_backbone_steps": 0,
            "warmup_steps": 2000,
            "backbone_warmup_steps": 2000,
        },
        "model": {"overrides": {"flow": {"train_max_delay": 5}}},
        "data": {"norm_stats": "compute"},
    },
    "dagger": {
        # Refinement on robot data plus the intervention segments; the post-training schedule
        # with a short warm-up and the post-trained model's normalisation (its actions must keep
        # meaning the same thing to the arbiter).
        "optim": {
            "lr": {"backbone": 1e-5, "action_expert": 3e-5, "world_model": 3e-5},
            "freeze_backbone_steps": 0,
            "warmup_steps": 200,
            "backbone_warmup_steps": 200,
        },
        "model": {"overrides": {"flow": {"train_max_delay": 5}}},
        "data": {"norm_stats": "checkpoint"},
    },
}


def recipe_defaults(recipe: str) -> dict[str, Any]:
    if recipe not in RECIPES:
        raise ConfigError(f"unknown recipe {recipe!r}; known: {sorted(RECIPES)}")
    return copy.deepcopy(RECIPES[recipe])


def load_config(
    path: str | Path | None = None,
    *,
    recipe: str | None = None,
    overrides: dict[str, Any] | None = None,
) -> TrainConfig:
    """Recipe defaults <- YAML file <- ``overrides`` (dotted keys allowed: ``{"optim.steps": 10}``)."""
    raw: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist")
        try:
            raw = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"{p}: not valid YAML: {e}") from e
        if not isinstance(raw, dict):
            raise ConfigError(f"{p}: the top level must be a mapping")
    flat = _expand_dotted(overrides or {})
    name = recipe or flat.get("recipe") or raw.get("recipe") or "posttrain"
    merged = recipe_defaults(str(name))
    _deep_merge(merged, raw)
    _deep_merge(merged, flat)
    merged["recipe"] = name
    return TrainConfig.from_dict(merged)


# ---------------------------------------------------------------------- paths
def expand_shards(spec: list[str], base: Path | None = None) -> list[str]:
    """Shard paths from paths, globs and ``@list.txt`` files; every entry must match something."""
    out: list[str] = []
    for s in spec:
        s = os.path.expanduser(str(s))
        if base is not None and not os.path.isabs(s.lstrip("@")):
            s = ("@" if s.startswith("@") else "") + str(base / s.lstrip("@"))
        if s.startswith("@"):
            lst = Path(s[1:])
            if not lst.is_file():
                raise ConfigError(f"shard list {lst} does not exist")
            lines = [x.strip() for x in lst.read_text().splitlines() if x.strip() and not x.startswith("#")]
            out.extend(expand_shards(lines, lst.parent))
        elif any(c in s for c in "*?["):
            hits = sorted(glob.glob(s, recursive=True))
            if not hits:
                raise ConfigError(f"shard pattern {s!r} matches no file")
            out.extend(hits)
        else:
            if not os.path.isfile(s):
                raise ConfigError(f"shard {s} does not exist")
            out.append(s)
    seen: set[str] = set()
    uniq = []
    for s in out:
        a = os.path.abspath(s)
        if a not in seen:
            seen.add(a)
            uniq.append(a)
    return uniq


def validate_paths(cfg: TrainConfig) -> dict[str, list[str]]:
    """Check every path the run needs and resolve the shard lists; raises :class:`ConfigError`."""
    shards = {d.name: expand_shards(d.shards) for d in cfg.data.datasets}
    ck = cfg.init.checkpoint
    if ck is not None and not (Path(ck) / "config.json").is_file():
        raise ConfigError(f"init.checkpoint {ck} is not a checkpoint directory (no config.json)")
    for label, p in (("init.backbone_weights", cfg.init.backbone_weights), ("init.tokenizer", cfg.init.tokenizer)):
        if p is not None and not Path(p).exists():
            raise ConfigError(f"{label} {p} does not exist")
    if cfg.init.teacher != "random" and not Path(cfg.init.teacher).is_dir():
        raise ConfigError(f"init.teacher {cfg.init.teacher} is not a directory (or use 'random')")
    if cfg.vlm.path is not None and not (Path(cfg.vlm.path) / "data.jsonl").is_file():
        raise ConfigError(f"vlm.path {cfg.vlm.path} has no data.jsonl")
    ns = cfg.data.norm_stats
    if ns.endswith(".json") and not Path(ns).is_file():
        raise ConfigError(f"data.norm_stats file {ns} does not exist")
    return shards


# ---------------------------------------------------------------------- helpers
def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _expand_dotted(d: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        parts = str(k).split(".")
        cur = out
        for p in parts[:-1]:
            cur = cur.setdefault(p, {})
            if not isinstance(cur, dict):
                raise ConfigError(f"override {k!r} conflicts with another override")
        cur[parts[-1]] = v
    return out


def _deep_merge(dst: dict[str, Any], src: dict[str, Any]) -> None:
    for k, v in src.items():
        if isinstance(v, dict) and isinstance(dst.get(k), dict) and k not in ("lr",):
            _deep_merge(dst[k], v)
        elif isinstance(v, dict) and isinstance(dst.get(k), dict):  # lr: merge per group
            dst[k] = {**dst[k], **v}
        else:
            dst[k] = copy.deepcopy(v)


def _build(tp: type, d: Any, where: str) -> Any:
    if not isinstance(d, dict):
        raise ConfigError(f"{where or 'config'} must be a mapping, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(tp)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown} in {where or 'config'}; known: {sorted(fields)}")
    nested = {
        "model": ModelConfig, "init": InitConfig, "data": DataConfig, "vlm": VLMConfig, "optim": OptimConfig,
        "parallel": ParallelConfig, "checkpoint": CheckpointConfig, "log": LogConfig,
    }
    kw: dict[str, Any] = {}
    for k, v in d.items():
        path = f"{where}.{k}" if where else k
        if tp is TrainConfig and k in nested:
            kw[k] = _build(nested[k], v or {}, path)
        elif tp is DataConfig and k == "datasets":
            if not isinstance(v, list):
                raise ConfigError("data.datasets must be a list")
            kw[k] = [_build(DatasetConfig, x, f"{path}[{i}]") for i, x in enumerate(v)]
        elif tp is DatasetConfig and k == "shards":
            kw[k] = [v] if isinstance(v, str) else list(v)
        elif k == "betas":
            kw[k] = tuple(float(x) for x in v)
        else:
            kw[k] = _coerce(fields[k].type, v, path)
    return tp(**kw)


def _coerce(tp: Any, v: Any, path: str) -> Any:
    """YAML reads ``1e-4`` as a string and ``3`` as an int: coerce to the annotated scalar type."""
    t = str(tp)
    try:
        if t in ("float", "float | None") and v is not None and not isinstance(v, bool):
            return float(v)
        if t in ("int", "int | None") and v is not None and not isinstance(v, bool):
            if isinstance(v, float) and not v.is_integer():
                raise ValueError(v)
            return int(float(v)) if isinstance(v, str) else int(v)
        if t == "bool" and not isinstance(v, bool):
            if isinstance(v, str) and v.lower() in ("true", "false", "1", "0", "yes", "no"):
                return v.lower() in ("true", "1", "yes")
            raise ValueError(v)
        if t.startswith("dict[str, float]"):
            return {str(k): float(x) for k, x in dict(v).items()}
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{path}: cannot read {v!r} as {t}") from e
    return v
