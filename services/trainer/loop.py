"""The training loop: one entry point for one CPU process, one GPU, or many nodes under torchrun.

``train(config)`` does, in order: refuse bad configs and missing paths; index the shards (corrupt
shards and frameless datasets skipped with counted warnings); build or load the model, tokenizer
and normalisation statistics; shard it (HSDP) when there is more than one rank; resume from the
run's latest checkpoint; then step: per micro-batch, ``L = L_CFM + L_WM + 0.05 L_VLM`` (a VLM
co-training batch rides along with each VLA micro-batch), gradient accumulation, clipping, AdamW
with three learning rates; metrics; checkpoints. It returns the final policy checkpoint directory.

Randomness is explicit and resumable: data randomness lives in the stream states (see
:mod:`services.trainer.data`); the model's (flow noise, eta, proprio masking) comes from a
generator re-seeded per micro-batch from (seed, step, global micro-batch index), so a resumed run,
and a run split over more ranks, draw the same numbers for the same micro-batch.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from services.trainer.config import ConfigError, TrainConfig, load_config, validate_paths

log = logging.getLogger("egosteer.trainer")
#: compute_loss metrics logged as they come (window means): the act-point pointer's loss, accuracy, error
EXTRA_METRICS = ("loss/act_point", "loss/act_depth", "loss/act_offset", "act_point/", "loss/reach_prior", "loss/locator", "locator/")


@dataclass
class TrainResult:
    run_dir: Path
    checkpoint: Path  # the final policy checkpoint (save_checkpoint layout)
    step: int
    metrics: dict[str, Any] = field(default_factory=dict)
    interrupted: bool = False  # stopped early by SIGTERM/SIGINT (after writing a checkpoint)


def micro_seed(seed: int, step: int, micro: int) -> int:
    """A 63-bit seed for one micro-batch (a counter-based stream: no generator state to save)."""
    x = (seed * 0x9E3779B97F4A7C15 + step * 0xBF58476D1CE4E5B9 + micro * 0x94D049BB133111EB + 1) % (1 << 64)
    x ^= x >> 31
    return x % (1 << 63)


def _to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def _setup_logging(is_main: bool) -> None:
    root = logging.getLogger()
    if not root.handlers:
        logging.basicConfig(level=logging.INFO if is_main else logging.WARNING,
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("egosteer").setLevel(logging.INFO if is_main else logging.WARNING)


def _deep_update(d: dict[str, Any], u: dict[str, Any]) -> dict[str, Any]:
    for k, v in u.items():
        if isinstance(v, dict) and isinstance(d.get(k), dict):
            _deep_update(d[k], v)
        else:
            d[k] = v
    return d


def resolve_model_config(cfg: TrainConfig, resume_dir: Path | None):
    """The EgoSteerConfig of this run: from the resumed run, else the init checkpoint or a named config,
    with ``model.overrides`` on top (the recipe sets flow.train_max_delay here)."""
    from services.policy.model import EgoSteerConfig, get_config
    from services.policy.model.checkpoint import read_config

    if resume_dir is not None:
        return read_config(resume_dir / "policy")
    base = read_config(cfg.init.checkpoint) if cfg.init.checkpoint else get_config(cfg.model.name)
    d = _deep_update(base.to_dict(), cfg.model.overrides or {})
    try:
        return EgoSteerConfig.from_dict(d)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"model.overrides do not give a valid model config: {e}") from e


def resolve_tokenizer(cfg: TrainConfig, model_cfg: Any, resume_dir: Path | None):
    from services.policy.model.tokenizer import load_tokenizer, train_tiny_tokenizer

    if resume_dir is not None:
        return load_tokenizer(resume_dir / "policy")
    if cfg.init.checkpoint:
        return load_tokenizer(cfg.init.checkpoint)
    if cfg.init.tokenizer:
        return load_tokenizer(cfg.init.tokenizer)
    if model_cfg.backbone.vocab_size > 100_000:
        raise ConfigError(f"{model_cfg.name} uses Qwen's tokenizer: set init.tokenizer (a local tokenizer.json)")
    return train_tiny_tokenizer()


def build_run_model(cfg: TrainConfig, model_cfg: Any, device: torch.device):
    """A fresh model (seeded), with released backbone weights or an init checkpoint's weights."""
    from services.policy.model import build_model, load_checkpoint

    model = build_model(model_cfg, seed=cfg.seed, backbone_weights=cfg.init.backbone_weights)
    if cfg.init.checkpoint:
        try:
            src = load_checkpoint(cfg.init.checkpoint, with_world_model=model_cfg.world_model.enabled)
            state = src.model.state_dict()
        except Exception as e:  # noqa: BLE001 - a deployment checkpoint without world-model weights
            if not model_cfg.world_model.enabled:
                raise
            log.warning("init checkpoint %s has no world-model weights (%s): the world model starts fresh",
                        cfg.init.checkpoint, e)
            src = load_checkpoint(cfg.init.checkpoint, with_world_model=False)
            state = {**{k: v for k, v in model.state_dict().items() if k.startswith("world_model.")},
                     **src.model.state_dict()}
        missing, unexpected = model.load_state_dict(state, strict=False)
        fresh = ("backbone.point_head.", "action_expert.point_embed.", "point_depth.", "point_offset.", "point_depth_slope.", "action_expert.reach_embed.",
                 "action_expert.reach_gain.", "action_expert.reach_fraction.", "reach_prior.", "locator.")
        for prefix in fresh:  # a pointer head or act-point embedding added now starts from its initialisation
            if any(k.startswith(prefix) for k in missing):
                log.info("init checkpoint %s has no %s: it starts fresh", cfg.init.checkpoint, prefix.rstrip("."))
        if [k for k in missing if not k.startswith(("world_model.", *fresh))] or unexpected:
            raise ConfigError(f"init checkpoint {cfg.init.checkpoint} does not fit the model config "
                              f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
        del src
    return model.to(device)


def build_teacher(cfg: TrainConfig, model_cfg: Any, device: torch.device, dtype: torch.dtype):
    from services.policy.model import DinoTeacher

    if not model_cfg.world_model.enabled:
        return None
    if cfg.init.teacher == "random":
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed + 7919)
            t = DinoTeacher.from_config(model_cfg.world_model)
    else:
        t = DinoTeacher.from_local_dir(cfg.init.teacher, model_cfg.world_model)
    return t.to(device=device, dtype=dtype if device.type == "cuda" else torch.float32)


class Trainer:
    """Holds a prepared run (model, optimizer, data, sinks); :meth:`run` trains it to the end."""

    def __init__(self, cfg: TrainConfig) -> None:
        from services.trainer.parallel import init_distributed

        self.cfg = cfg
        self.info = init_distributed(cfg.parallel.device, cfg.parallel.backend)
        _setup_logging(self.info.is_main)
        self.run_dir = Path(cfg.run_dir)
        self._closed = False
        self._stop = False
        self.feed = None
        self.sink = None
        try:
            self._prepare()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ setup
    def _prepare(self) -> None:
        from services.policy.model import EgoSteerTransform
        from services.trainer import normstats
        from services.trainer.checkpoint import find_resume, load_training_checkpoint
        from services.trainer.data import DataFeed, StreamSpec, build_datasets, mixture_table
        from services.trainer.episodes import WarnOnce
        from services.trainer.flops import FlopsModel, device_peak
        from services.trainer.metrics import MetricsSink
        from services.trainer.parallel import broadcast_object, build_mesh, parallelize, precision_dtype
        from services.trainer.schedule import BackboneFreeze, Schedule, param_groups

        cfg, info = self.cfg, self.info
        if cfg.parallel.cpu_threads:
            torch.set_num_threads(cfg.parallel.cpu_threads)
        shard_paths = validate_paths(cfg)  # refuses missing paths before anything heavy
        if info.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        resume = find_resume(self.run_dir, info) if cfg.checkpoint.resume else None
        if resume is None and not cfg.checkpoint.resume and (self.run_dir / "checkpoints" / "latest").is_file():
            raise ConfigError(f"{self.run_dir} already has checkpoints; resume (checkpoint.resume) or use a new run_dir")
        self.resume_dir = resume
        if info.is_main:
            (self.run_dir / "config.yaml").write_text(cfg.to_yaml())

        self.model_cfg = mc = resolve_model_config(cfg, resume)
        if mc.world_model.enabled and cfg.init.teacher == "random" and mc.world_model.teacher_config is None:
            raise ConfigError(f"{mc.name}'s world model regresses DINOv3 ViT-L/16 features: set init.teacher to a "
                              "local DINOv3 directory")
        tokenizer = resolve_tokenizer(cfg, mc, resume)

        # data sets: indexed once on rank 0, shared with the others
        self.warn = WarnOnce(log)
        specs = None
        if info.is_main:
            cache = cfg.data.index_cache or str(self.run_dir / "index")
            specs = build_datasets(cfg.data.datasets, shard_paths, cache, self.warn, balance=cfg.data.balance)
            for row in mixture_table(specs):
                log.info("dataset %(dataset)s: %(shards)d shards, %(episodes)d episodes, %(frames)d frames, "
                         "weight %(weight)g -> p = %(probability).4f%(role)s",
                         dict(row, role="" if row["action_loss"] else " (pointer only: no action loss)"))
        self.specs = specs = broadcast_object(specs, info)
        self.index_skipped = dict(self.warn.counts)

        # normalisation statistics
        stats, source = None, cfg.data.norm_stats
        if resume is not None:
            stats, source = normstats.load_norm_stats(resume / "policy" / "norm_stats.json"), "resumed run"
        elif cfg.data.norm_stats == "checkpoint":
            stats = normstats.load_norm_stats(Path(cfg.init.checkpoint) / "norm_stats.json")
        elif cfg.data.norm_stats.endswith(".json"):
            stats = normstats.load_norm_stats(cfg.data.norm_stats)
        elif info.is_main:
            t0 = time.perf_counter()
            stats = normstats.compute_from_datasets(specs, mc, cfg.data.norm_stats_samples, cfg.seed, self.warn)
            normstats.save_norm_stats(stats, self.run_dir / "norm_stats.json",
                                      {"samples": cfg.data.norm_stats_samples, "datasets": [s.name for s in specs]})
            log.info("norm stats from %d random samples in %.1f s", cfg.data.norm_stats_samples, time.perf_counter() - t0)
        self.norm_source = source
        stats = broadcast_object(stats, info)
        self.transform = EgoSteerTransform(mc, tokenizer, stats)

        # model, teacher, sharding, optimizer
        self.device = info.device
        self.dtype = precision_dtype(cfg.parallel.precision, self.device)
        if cfg.parallel.flex_attention and self.device.type != "cuda":
            raise ConfigError("parallel.flex_attention needs a GPU: FlexAttention has no backward on CPU in this torch")
        model = build_run_model(cfg, mc, self.device)
        self.teacher = build_teacher(cfg, mc, self.device, self.dtype)
        self.flops = FlopsModel.from_model(model, self.teacher.vit if self.teacher is not None else None)
        self.mesh = build_mesh(info, cfg.parallel.shard_size)
        self.model = parallelize(model, info, self.mesh, precision=self.dtype,
                                 activation_checkpointing=cfg.parallel.activation_checkpointing,
                                 compile=cfg.parallel.compile, flex_attention=cfg.parallel.flex_attention)
        self.sharded = self.mesh is not None
        self.schedule = Schedule(cfg.optim)
        self.freeze = BackboneFreeze(self.model)
        o = cfg.optim
        self.optimizer = torch.optim.AdamW(param_groups(self.model, o.weight_decay), lr=0.0, betas=o.betas, eps=o.eps,
                                           fused=self.device.type == "cuda" or None)
        self.ema = None
        if o.ema_decay is not None:
            from services.trainer.ema import WeightEMA

            self.ema = WeightEMA(self.model, o.ema_decay)
        self.step = 0
        self.samples_seen = 0
        self.nonfinite_steps = 0
        data_state = None
        if resume is not None:
            # The saved optimizer holds backbone state only if some step before the checkpoint trained
            # the backbone: freeze as during the last completed step, so the structures match.
            done = int(json.loads((resume / "trainer.json").read_text())["step"])
            self.freeze.apply(self.schedule.backbone_frozen(max(done - 1, 0)))
            ts, data_state = load_training_checkpoint(resume, model=self.model, optimizer=self.optimizer, info=info,
                                                      ema=self.ema)
            self.step, self.samples_seen = int(ts["step"]), int(ts["samples_seen"])
            self.nonfinite_steps = int(ts.get("nonfinite_steps", 0))
            log.info("resumed from %s at step %d", resume, self.step)
            if ts.get("world") != info.world:
                log.warning("checkpoint written by %s ranks, resumed on %s: model and optimizer are resharded, "
                            "the data streams restart", ts.get("world"), info.world)

        # data
        per_rank = o.batch_size // o.grad_accum
        if per_rank % info.world:
            raise ConfigError(f"batch {o.batch_size} / grad_accum {o.grad_accum} = {per_rank} does not split over "
                              f"{info.world} ranks")
        self.micro_batch = per_rank // info.world
        vlm_spec = None
        if cfg.vlm.path and cfg.vlm.batch_size > 0:
            from services.trainer.vlm import VLMEncoder, VLMSpec

            vlm_spec = VLMSpec.from_dir(cfg.vlm.path, cfg.vlm.batch_size,
                                        VLMEncoder(mc, tokenizer, cfg.vlm.max_tokens, cfg.vlm.max_pixels))
        self.vlm_weight = mc.vlm_loss_weight if cfg.vlm.loss_weight is None else cfg.vlm.loss_weight
        self.point_weight = cfg.vlm.point_loss_weight
        if self.point_weight > 0 and mc.backbone.point_head_dim <= 0:
            raise ConfigError("vlm.point_loss_weight > 0 needs a pointer head: set model.overrides "
                              "{backbone: {point_head_dim: 64}}")
        spec = StreamSpec(
            datasets=specs, model_cfg=mc, transform=self.transform, seed=cfg.seed, rank=info.rank, world=info.world,
            streams=cfg.data.streams, micro_batch=self.micro_batch, buffer_size=cfg.data.buffer_size,
            window=cfg.data.window, keep_prob=cfg.data.keep_prob, max_delay=mc.flow.train_max_delay,
            partition_shards=cfg.data.partition_shards, vlm=vlm_spec, digest=cfg.log.batch_digest,
        )
        if info.is_main:
            from services.trainer.episodes import SampleAssembler

            gb = SampleAssembler(mc).bytes_per_sample(1) * cfg.data.buffer_size / 1e9
            log.info("shuffle buffer: %d samples per rank (about %.2f GB of images per rank, head camera)",
                     cfg.data.buffer_size, gb)
        self.feed = DataFeed(spec, num_workers=cfg.data.num_workers, prefetch_factor=cfg.data.prefetch_factor,
                             mp_context=cfg.data.mp_context, state=data_state)

        # metrics
        self.peak, self.peak_source = (device_peak(self.device, self.dtype, cfg.log.peak_flops)
                                       if info.is_main else (0.0, ""))
        self.sink = MetricsSink(self.run_dir, total_steps=o.steps, start_step=self.step, progress=cfg.log.progress,
                                jsonl=cfg.log.jsonl, bus_connect=cfg.log.bus_connect, bus_robot_id=cfg.log.bus_robot_id,
                                enabled=info.is_main)
        if info.is_main:
            log.info("peak %.3g FLOP/s per device (%s); %d rank(s), micro-batch %d x %d accumulation; mesh %s",
                     self.peak, self.peak_source, info.world, self.micro_batch, o.grad_accum,
                     None if self.mesh is None else tuple(self.mesh.shape))

    # ------------------------------------------------------------------ the loop
    def _autocast(self):
        if not self.sharded and self.dtype == torch.bfloat16:
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _trainable(self) -> list[torch.nn.Parameter]:
        return [p for p in self.model.parameters() if p.requires_grad and p.grad is not None]

    def _stop_requested(self) -> bool:
        """Whether any rank got SIGTERM/SIGINT (agreed on by all ranks, so they stop at the same step)."""
        flag = torch.tensor([1.0 if self._stop else 0.0], device=self.device if self.info.distributed else "cpu")
        if self.info.distributed:
            import torch.distributed as dist

            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item() > 0)

    def _install_signals(self) -> dict[int, Any]:
        import signal
        import threading

        self._stop = False
        if threading.current_thread() is not threading.main_thread():
            return {}

        def handler(signum, _frame) -> None:
            if self._stop:  # a second signal: stop now
                raise KeyboardInterrupt
            self._stop = True
            log.warning("signal %d: finishing this step, writing a checkpoint, then stopping", signum)

        return {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}

    def run(self) -> TrainResult:
        import signal

        from services.trainer.parallel import all_reduce_mean

        cfg, info, o = self.cfg, self.info, self.cfg.optim
        model, opt = self.model, self.optimizer
        model.train()
        previous_handlers = self._install_signals()
        interrupted = False
        gen = torch.Generator(device=self.device)
        gc_interval = cfg.parallel.gc_interval
        gc_was_enabled = gc.isenabled()
        if gc_interval:
            gc.collect()
            gc.freeze()  # the long-lived setup objects are never scanned again
            gc.disable()
        window = self._new_window()
        last: dict[str, Any] = {}
        last_ckpt = None
        try:
            while self.step < o.steps:
                step = self.step
                frozen = self.schedule.backbone_frozen(step)
                if self.freeze.apply(frozen) and info.is_main and step > 0:
                    log.info("step %d: backbone %s", step, "frozen" if frozen else "unfrozen")
                lrs = self.schedule.apply(opt, step)
                for m in range(o.grad_accum):
                    item = self.feed.next()
                    batch = _to_device(item["batch"], self.device)
                    gen.manual_seed(micro_seed(cfg.seed, step, info.rank * o.grad_accum + m))
                    if self.sharded:
                        model.set_requires_gradient_sync(m == o.grad_accum - 1)
                    with self._autocast():
                        out = model.compute_loss(batch, teacher=self.teacher, generator=gen)
                        loss = out.loss
                        l_vlm = l_point = None
                        if item.get("vlm") is not None and (self.vlm_weight > 0 or self.point_weight > 0):
                            l_vlm, l_point = model.vlm_losses(_to_device(item["vlm"], self.device))
                            loss = loss + self.vlm_weight * l_vlm
                            if l_point is not None and self.point_weight > 0:
                                loss = loss + self.point_weight * l_point
                                window["point"] += float(l_point.detach())
                    (loss / o.grad_accum).backward()
                    window["sums"] += torch.tensor([
                        float(loss.detach()), float(out.cfm.detach()), float(out.wm.detach()) if out.wm is not None else 0.0,
                        float(l_vlm.detach()) if l_vlm is not None else 0.0, 1.0], dtype=torch.float64)
                    for k, v in out.metrics.items():  # the policy's own pointer (act_point), when on
                        if k.startswith(EXTRA_METRICS):
                            window["extra"][k] = window["extra"].get(k, 0.0) + v
                    fm, ft = self.flops.batch_flops(item["batch"], item.get("vlm"), backbone_frozen=frozen)
                    window["flops"] += fm
                    window["flops_total"] += ft
                    window["tokens"] += float(item["batch"]["attention_mask"].sum())
                    if item.get("vlm") is not None:
                        window["tokens"] += float(item["vlm"]["attention_mask"].sum())
                    window["samples"] += len(item["batch"]["input_ids"])
                    if "digest" in item:
                        window["digests"].append(item["digest"])
                params = self._trainable()
                gnorm = torch.nn.utils.clip_grad_norm_(params, o.clip_grad_norm) if params else torch.tensor(0.0)
                gnorm = gnorm.full_tensor() if hasattr(gnorm, "full_tensor") else gnorm
                gnorm_f = float(gnorm)
                if math.isfinite(gnorm_f):
                    opt.step()
                    if self.ema is not None:
                        self.ema.update(model)
                else:  # a bad batch must not end (or poison) a long run: skip the update, count it
                    self.nonfinite_steps += 1
                    log.warning("step %d: non-finite gradient norm, update skipped (%d so far)", step, self.nonfinite_steps)
                opt.zero_grad(set_to_none=True)
                self.step += 1
                self.samples_seen += self.micro_batch * o.grad_accum * info.world
                window["steps"] += 1
                if gc_interval and self.step % gc_interval == 0:
                    gc.collect(1)
                if self.step % cfg.log.every == 0 or self.step == o.steps:
                    last = self._log(window, lrs, gnorm_f, frozen, all_reduce_mean)
                    window = self._new_window()
                self.sink.advance()
                stop = self._stop_requested()
                if self.step % cfg.checkpoint.every == 0 or self.step == o.steps or stop:
                    last_ckpt = self.save()
                if stop:
                    interrupted = True
                    log.warning("stopped at step %d of %d; the run resumes from %s", self.step, o.steps, last_ckpt)
                    break
        finally:
            for sig, h in previous_handlers.items():
                signal.signal(sig, h)
            if gc_interval:
                gc.unfreeze()
                if gc_was_enabled:
                    gc.enable()
        if last_ckpt is None and self.resume_dir is not None and self.step >= o.steps:
            last_ckpt = self.resume_dir  # the run was already complete: nothing new to write
        final = (last_ckpt or self.save()) / "policy"
        if info.is_main and not interrupted:
            (self.run_dir / "final").write_text(str(final))
        return TrainResult(self.run_dir, final, self.step, last, interrupted)

    def _new_window(self) -> dict[str, Any]:
        """The sums one logging window accumulates (reset after every log line)."""
        return {"t0": time.perf_counter(), "wait": self.feed.wait_s, "tokens": 0.0, "flops": 0.0, "flops_total": 0.0,
                "samples": 0, "sums": torch.zeros(5, dtype=torch.float64), "steps": 0, "digests": [], "point": 0.0,
                "extra": {}}

    def _log(self, w: dict[str, Any], lrs: dict[str, float], gnorm: float, frozen: bool, reduce) -> dict[str, Any]:
        info = self.info
        vals = torch.cat([w["sums"], torch.tensor([w["tokens"], w["flops"], w["flops_total"], float(w["samples"]), w["point"]],
                                                  dtype=torch.float64)]).to(self.device if info.distributed else "cpu")
        if info.distributed:
            vals = reduce(vals, info) * info.world  # sums over ranks
        vals = vals.cpu()
        n = max(float(vals[4]), 1.0)
        dt = max(time.perf_counter() - w["t0"], 1e-9)
        rec: dict[str, Any] = {
            "loss": float(vals[0]) / n, "loss/cfm": float(vals[1]) / n, "loss/wm": float(vals[2]) / n,
            "loss/vlm": float(vals[3]) / n, "loss/point": float(vals[9]) / n, "grad_norm": gnorm, **{f"lr/{k}": v for k, v in lrs.items()},
            "samples_per_s": float(vals[8]) / dt, "tokens_per_s": float(vals[5]) / dt,
            "tflops_per_s": float(vals[6]) / dt / 1e12,
            "mfu": float(vals[6]) / dt / (self.peak * info.world) if self.peak else 0.0,
            "data_wait_s": self.feed.wait_s - w["wait"], "step_time_s": dt / max(w["steps"], 1),
            "backbone_frozen": frozen, "samples_seen": self.samples_seen, "nonfinite_steps": self.nonfinite_steps,
        }
        rec["data_wait_frac"] = rec["data_wait_s"] / dt
        for k, v in w.get("extra", {}).items():  # this rank's mean over the window's micro-batches
            rec[k] = v / max(w["steps"] * self.cfg.optim.grad_accum, 1)
        skipped = {**self.index_skipped}
        for k, v in self.feed.skipped().items():
            skipped[k] = skipped.get(k, 0) + v
        for k, v in skipped.items():
            rec[f"data/skipped/{k}"] = v
        if w["digests"]:
            rec["digests"] = w["digests"]
        self.sink.log(self.step, rec)
        return rec

    # ------------------------------------------------------------------ checkpoints
    def save(self) -> Path:
        from services.trainer.checkpoint import save_training_checkpoint
        from services.trainer.data import mixture_table

        cfg = self.cfg
        meta = {"step": self.step, "recipe": cfg.recipe, "samples_seen": self.samples_seen,
                "datasets": mixture_table(self.specs), "norm_stats": self.norm_source,
                "train_max_delay": self.model_cfg.flow.train_max_delay, "train_config": cfg.to_dict()}
        ts = {"step": self.step, "samples_seen": self.samples_seen, "world": self.info.world,
              "nonfinite_steps": self.nonfinite_steps, "recipe": cfg.recipe, "config": cfg.to_dict(),
              "skipped": self.feed.skipped(), "ema_updates": self.ema.updates if self.ema is not None else None}
        t0 = time.perf_counter()
        d = save_training_checkpoint(self.run_dir, self.step, model=self.model, optimizer=self.optimizer,
                                     transform=self.transform, info=self.info, data_state=self.feed.state_dict(),
                                     trainer_state=ts, metadata=meta, keep=cfg.checkpoint.keep, ema=self.ema)
        if self.info.is_main:
            log.info("checkpoint %s (%.1f s)", d, time.perf_counter() - t0)
        return d

    def close(self) -> None:
        from services.trainer.parallel import shutdown

        if self._closed:
            return
        self._closed = True
        if self.feed is not None:
            self.feed.close()
        if self.sink is not None:
            self.sink.close()
        shutdown(self.info)


def as_config(config: TrainConfig | dict[str, Any] | str | Path, overrides: dict[str, Any] | None = None) -> TrainConfig:
    if isinstance(config, TrainConfig):
        if overrides:
            d = config.to_dict()
            from services.trainer.config import _deep_merge, _expand_dotted

            _deep_merge(d, _expand_dotted(overrides))
            return TrainConfig.from_dict(d)
        return config.validate()
    if isinstance(config, dict):
        from services.trainer.config import _deep_merge, _expand_dotted, recipe_defaults

        base = recipe_defaults(str(config.get("recipe", "posttrain")))
        _deep_merge(base, config)
        _deep_merge(base, _expand_dotted(overrides or {}))
        return TrainConfig.from_dict(base)
    return load_config(config, overrides=overrides)


def train(config: TrainConfig | dict[str, Any] | str | Path, overrides: dict[str, Any] | None = None) -> TrainResult:
    """Train to ``optim.steps`` (resuming the run if it has checkpoints); returns the final checkpoint.

    ``config`` is a :class:`TrainConfig`, a dict in the YAML layout (recipe defaults filled in), or a
    YAML path. Under torchrun every rank calls this; on one CPU it just runs.
    """
    cfg = as_config(config, overrides)
    t = Trainer(cfg)
    try:
        return t.run()
    finally:
        t.close()
