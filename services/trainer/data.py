"""Streaming data: per-dataset shard streams, the weighted mixture, its shuffle buffer, worker loading.

Paper appendix C ("Training Infrastructure", "Data Processing"):

- per dataset, a stream picks shards at random (a fresh permutation per pass, so every shard is read
  once per pass), reads each episode sequentially, keeps each candidate frame with p = 0.2 and caches
  the kept samples in a sliding window from which it emits in random order;
- a mixture draws dataset i with probability proportional to ``w_i * sqrt(n_i)`` (quality score,
  frame count) into a shuffle buffer (16,384 by default) from which batches are drawn at random.

Determinism and resumption. A rank runs ``S`` independent *streams* (``data.streams``); global
stream ``g = rank * S + s`` has its own seeded generators and, when there are enough shards, its
own shards. Batches come from the streams in round-robin order whatever the number of worker
processes, so the batch sequence depends only on (seed, world size * S). Each batch carries its
stream's state *after* producing it (generator states, shard cursor, and the buffer and window as
compact references (dataset, shard, episode, t, instruction, delay)). The training process keeps
the state of the last batch it consumed from each stream; a resumed stream re-reads the referenced
episodes to rebuild its buffer exactly, so the next batch is bit-for-bit the one an uninterrupted
run would have drawn. Rank r of a world of 2 with S = 1 sees the same batches as micro-batch r of
one process with S = 2 and two accumulation steps: that is what the distributed test compares.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any, Iterator, Protocol

import numpy as np
import torch

from services.trainer.episodes import LoadedEpisode, SampleAssembler, SampleError, ShardIndex, WarnOnce, load_episode

log = logging.getLogger("egosteer.trainer.data")

Ref = tuple[int, int, int, int, int, int]  # dataset, shard, episode, t, instruction, delay


# ---------------------------------------------------------------------- dataset description
@dataclass
class DatasetSpec:
    """What every stream needs to know about one dataset (picklable, sent to workers)."""

    name: str
    weight: float
    segments: str
    shards: list[ShardIndex]  # usable shards only (corrupt and empty ones are dropped)
    action_loss: bool = True  # False: chunks masked out of L_CFM (DatasetConfig.action_loss)

    def finish(self, sample: dict[str, Any]) -> dict[str, Any]:
        """An assembled sample as this dataset trains it: without action loss every chunk step is masked."""
        if not self.action_loss:
            sample["action_mask"] = np.zeros_like(np.asarray(sample["action_mask"], dtype=bool))
        return sample

    @property
    def frames(self) -> int:
        """n_i of the paper: frames for whole episodes, anchor frames for intervention data."""
        return sum(s.frames for s in self.shards) if self.segments == "all" else sum(s.anchors for s in self.shards)

    @property
    def sampling_weight(self) -> float:
        return self.weight * math.sqrt(self.frames)


def mixture_probabilities(specs: list[DatasetSpec]) -> np.ndarray:
    w = np.array([s.sampling_weight for s in specs], dtype=np.float64)
    if not np.all(w > 0):
        raise ValueError("every dataset in the mixture needs frames")
    return w / w.sum()


def _gen(*key: int | str) -> np.random.Generator:
    """A generator derived from a key path (seed, stream, purpose...), independent of call order."""
    ints = [int.from_bytes(k.encode()[:8].ljust(8, b"\0"), "little") if isinstance(k, str) else int(k) for k in key]
    return np.random.default_rng(ints)


def _rng_state(g: np.random.Generator) -> dict[str, Any]:
    return g.bit_generator.state


def _set_rng(g: np.random.Generator, st: dict[str, Any]) -> None:
    g.bit_generator.state = st


class Source(Protocol):
    def next(self) -> tuple[Ref, dict[str, Any]]: ...


# ---------------------------------------------------------------------- one dataset, one stream
class DatasetStream:
    """Random shard order, sequential episodes, p = keep_prob retention, sliding-window emission."""

    def __init__(self, spec: DatasetSpec, d: int, shard_ids: list[int], assembler: SampleAssembler,
                 *, seed: int, stream: int, window: int, keep_prob: float, max_delay: int, warn: WarnOnce) -> None:
        self.spec, self.d, self.shard_ids = spec, d, list(shard_ids)
        self.asm, self.seed, self.g = assembler, seed, stream
        self.window_size, self.keep_prob, self.max_delay = window, keep_prob, max_delay
        self.warn = warn
        self.rng = _gen(seed, stream, d, "stream")
        self.epoch, self.pos, self.episode = 0, 0, 0  # shard permutation pass, index in it, next episode
        self.window: list[tuple[Ref, dict[str, Any]]] = []
        self.visited: Counter[int] = Counter()  # shard -> times opened (tests: every shard is visited)
        self._loaded_in_pass = 0

    # -- shard order
    def _perm(self, epoch: int) -> np.ndarray:
        return _gen(self.seed, self.g, self.d, "perm", epoch).permutation(len(self.shard_ids))

    def _current(self) -> tuple[int, int]:
        """(shard id, episode index) of the next episode to read, advancing over finished shards."""
        while True:
            perm = self._perm(self.epoch)
            if self.pos >= len(perm):
                if self._loaded_in_pass == 0:  # not chance: no episode of the pass could be read
                    raise SampleError("empty_dataset", f"dataset {self.spec.name!r}: no episode readable in a full pass")
                self.epoch, self.pos, self.episode, self._loaded_in_pass = self.epoch + 1, 0, 0, 0
                continue
            sid = self.shard_ids[int(perm[self.pos])]
            if self.episode >= len(self.spec.shards[sid].episodes):
                self.pos, self.episode = self.pos + 1, 0
                continue
            if self.episode == 0:
                self.visited[sid] += 1
            return sid, self.episode

    def _load(self, sid: int, e: int) -> LoadedEpisode:
        sh = self.spec.shards[sid]
        return load_episode(sh.path, sh.episodes[e], self.asm.cameras, self.spec.segments)

    def _fill_one_episode(self) -> None:
        sid, e = self._current()
        self.episode += 1
        try:
            le = self._load(sid, e)
        except SampleError as err:
            self.warn(err.cause, str(err))
            return
        self._loaded_in_pass += 1
        n = len(le.anchors)
        keep = self.rng.random(n) < self.keep_prob  # drawn whatever happens next: deterministic
        kept = le.anchors[keep]
        instr = self.rng.integers(0, len(le.ep.instructions), size=len(kept))
        delay = self.rng.integers(0, self.max_delay + 1, size=len(kept))
        for t, ins, dl in zip(kept.tolist(), instr.tolist(), delay.tolist()):
            ref: Ref = (self.d, sid, e, int(t), int(ins), int(dl))
            try:
                self.window.append((ref, self.spec.finish(self.asm.assemble(le, *ref[3:]))))
            except SampleError as err:
                self.warn(err.cause, str(err))

    def next(self) -> tuple[Ref, dict[str, Any]]:
        while len(self.window) < self.window_size:
            self._fill_one_episode()
        i = int(self.rng.integers(len(self.window)))
        self.window[i], self.window[-1] = self.window[-1], self.window[i]
        return self.window.pop()

    # -- state
    def state_dict(self) -> dict[str, Any]:
        return {"rng": _rng_state(self.rng), "epoch": self.epoch, "pos": self.pos, "episode": self.episode,
                "window": [list(r) for r, _ in self.window], "loaded_in_pass": self._loaded_in_pass}

    def load_state_dict(self, st: dict[str, Any], cache: "EpisodeCache") -> None:
        _set_rng(self.rng, st["rng"])
        self.epoch, self.pos, self.episode = int(st["epoch"]), int(st["pos"]), int(st["episode"])
        self._loaded_in_pass = int(st["loaded_in_pass"])
        self.window = cache.samples(st["window"])


class EpisodeCache:
    """Rebuilds referenced samples on resume, reading each referenced episode once."""

    def __init__(self, specs: list[DatasetSpec], asm: SampleAssembler, warn: WarnOnce) -> None:
        self.specs, self.asm, self.warn = specs, asm, warn
        self._eps: dict[tuple[int, int, int], LoadedEpisode] = {}

    def sample(self, ref: Ref) -> dict[str, Any]:
        d, sid, e = ref[:3]
        if (d, sid, e) not in self._eps:
            spec = self.specs[d]
            sh = spec.shards[sid]
            self._eps[(d, sid, e)] = load_episode(sh.path, sh.episodes[e], self.asm.cameras, spec.segments)
        return self.specs[d].finish(self.asm.assemble(self._eps[(d, sid, e)], *ref[3:]))

    def samples(self, refs: list[list[int]]) -> list[tuple[Ref, dict[str, Any]]]:
        """Rebuild saved references; one whose episode no longer reads is dropped (and counted)."""
        out = []
        for r in refs:
            ref = tuple(int(x) for x in r)
            try:
                out.append((ref, self.sample(ref)))  # type: ignore[arg-type]
            except (SampleError, IndexError) as e:
                self.warn("resume_ref_lost", f"{ref}: {e}")
        return out

    def clear(self) -> None:
        self._eps.clear()


# ---------------------------------------------------------------------- the mixture
class Mixture:
    """Draw dataset i with probability p_i into a shuffle buffer; emit a random buffer element.

    The buffer is filled to capacity first; afterwards every emission replaces the emitted slot with
    one fresh draw, so the buffer stays full and each emission costs exactly one draw.
    """

    def __init__(self, sources: list[Source], probs: np.ndarray, capacity: int, rng: np.random.Generator) -> None:
        if len(sources) != len(probs):
            raise ValueError("one probability per source")
        self.sources, self.probs, self.capacity, self.rng = sources, np.asarray(probs, np.float64), capacity, rng
        self.buffer: list[tuple[Ref, dict[str, Any]]] = []
        self.drawn: Counter[int] = Counter()

    def _draw(self) -> tuple[Ref, dict[str, Any]]:
        while True:
            d = int(self.rng.choice(len(self.sources), p=self.probs))
            try:
                out = self.sources[d].next()
            except SampleError as e:
                if e.cause != "empty_dataset":
                    raise
                # Every episode of this dataset failed to read: drop it rather than end the run.
                log.error("%s; dropping it from the mixture", e)
                p = self.probs.copy()
                p[d] = 0.0
                if p.sum() <= 0:
                    raise RuntimeError("no dataset of the mixture can be read") from e
                self.probs = p / p.sum()
                continue
            self.drawn[d] += 1
            return out

    def next(self) -> tuple[Ref, dict[str, Any]]:
        while len(self.buffer) < self.capacity:
            self.buffer.append(self._draw())
        i = int(self.rng.integers(len(self.buffer)))
        out = self.buffer[i]
        self.buffer[i] = self._draw()
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"rng": _rng_state(self.rng), "buffer": [list(r) for r, _ in self.buffer], "drawn": dict(self.drawn),
                "probs": self.probs.tolist()}

    def load_state_dict(self, st: dict[str, Any], cache: EpisodeCache) -> None:
        _set_rng(self.rng, st["rng"])
        self.probs = np.asarray(st.get("probs", self.probs), np.float64)
        self.buffer = cache.samples(st["buffer"])
        self.drawn = Counter({int(k): int(v) for k, v in st["drawn"].items()})


# ---------------------------------------------------------------------- one stream: batches
@dataclass
class StreamSpec:
    """Everything a worker needs to build its streams (picklable)."""

    datasets: list[DatasetSpec]
    model_cfg: Any  # EgoSteerConfig
    transform: Any  # EgoSteerTransform
    seed: int
    rank: int
    world: int
    streams: int  # per rank
    micro_batch: int
    buffer_size: int  # per rank
    window: int
    keep_prob: float
    max_delay: int
    partition_shards: bool
    vlm: Any = None  # VLMSpec or None
    digest: bool = False

    def shards_for(self, g: int, d: int) -> list[int]:
        n = len(self.datasets[d].shards)
        total = self.world * self.streams
        if self.partition_shards and n >= total:
            return list(range(g % total, n, total))
        return list(range(n))


class Stream:
    """One global stream g: mixture -> transform (augmentations) -> collated micro-batch (+ VLM batch)."""

    def __init__(self, spec: StreamSpec, s: int) -> None:
        self.spec, self.s = spec, s
        self.g = spec.rank * spec.streams + s
        self.warn = WarnOnce()
        self.asm = SampleAssembler(spec.model_cfg)
        self.sources = [
            DatasetStream(ds, d, spec.shards_for(self.g, d), self.asm, seed=spec.seed, stream=self.g,
                          window=spec.window, keep_prob=spec.keep_prob, max_delay=spec.max_delay, warn=self.warn)
            for d, ds in enumerate(spec.datasets)
        ]
        cap = max(1, spec.buffer_size // spec.streams)
        self.mixture = Mixture(self.sources, mixture_probabilities(spec.datasets), cap, _gen(spec.seed, self.g, "mix"))
        self.tf_rng = _gen(spec.seed, self.g, "transform")
        self.vlm = (spec.vlm.source(spec.seed, self.g, self.warn, spec.world * spec.streams)
                    if spec.vlm is not None else None)
        self.produced = 0

    def produce(self) -> dict[str, Any]:
        from services.policy.model import InputError

        t0 = time.perf_counter()
        items, refs = [], []
        failures = 0
        while len(items) < self.spec.micro_batch:
            ref, raw = self.mixture.next()
            try:
                items.append(self.spec.transform(raw, train=True, rng=self.tf_rng))
                refs.append(ref)
                failures = 0
            except InputError as e:
                self.warn("input_error", str(e))
                failures += 1
                if failures > 1000:  # not bad luck: the data and the model config disagree
                    raise RuntimeError(f"1000 samples in a row were refused by the transform, last: {e}") from e
        batch = self.spec.transform.collate(items)
        vlm = self.vlm.next_batch() if self.vlm is not None else None
        self.produced += 1
        out = {"stream": self.s, "batch": batch, "vlm": vlm, "state": self.state_dict(),
               "produce_s": time.perf_counter() - t0, "refs": refs}
        if self.spec.digest:
            out["digest"] = batch_digest(batch)
        return out

    def state_dict(self) -> dict[str, Any]:
        return {
            "g": self.g, "produced": self.produced, "tf_rng": _rng_state(self.tf_rng),
            "mixture": self.mixture.state_dict(), "sources": [x.state_dict() for x in self.sources],
            "vlm": self.vlm.state_dict() if self.vlm is not None else None, "skipped": dict(self.warn.counts),
        }

    def load_state_dict(self, st: dict[str, Any]) -> None:
        if int(st["g"]) != self.g:
            raise ValueError(f"state of stream {st['g']} given to stream {self.g}")
        cache = EpisodeCache(self.spec.datasets, self.asm, self.warn)
        self.produced = int(st["produced"])
        _set_rng(self.tf_rng, st["tf_rng"])
        for src, s in zip(self.sources, st["sources"]):
            src.load_state_dict(s, cache)
        self.mixture.load_state_dict(st["mixture"], cache)
        if self.vlm is not None and st.get("vlm") is not None:
            self.vlm.load_state_dict(st["vlm"])
        self.warn.counts.update(st.get("skipped") or {})
        cache.clear()


def batch_digest(batch: dict[str, torch.Tensor]) -> str:
    import hashlib

    h = hashlib.sha1()
    for k in sorted(batch):
        v = batch[k]
        if isinstance(v, torch.Tensor):
            h.update(k.encode())
            h.update(v.contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


# ---------------------------------------------------------------------- workers
class StreamIterable(torch.utils.data.IterableDataset):
    """Round-robin over this rank's streams, split across DataLoader workers (w takes every nw-th).

    ``offset`` rotates the round-robin start so that a resumed loader continues with the stream
    that would have come next.
    """

    def __init__(self, spec: StreamSpec, states: dict[int, dict[str, Any]] | None = None, offset: int = 0) -> None:
        super().__init__()
        self.spec, self.states, self.offset = spec, states or {}, offset
        self.trainer_pid = os.getpid()

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = torch.utils.data.get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        S = self.spec.streams
        if S % nw:
            raise ValueError(f"{S} streams cannot be split over {nw} workers")
        if info is not None:
            import signal

            # A SIGTERM/SIGINT to the process group is the trainer's to handle (it checkpoints and
            # stops); workers end when the trainer closes the loader or dies.
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            _exit_with(self.trainer_pid)
            torch.set_num_threads(1)
            try:
                import cv2

                cv2.setNumThreads(1)
            except ImportError:  # pragma: no cover
                pass
        order = [(self.offset + wid + j * nw) % S for j in range(S // nw)]
        streams: dict[int, Stream] = {}
        for s in order:
            st = Stream(self.spec, s)
            if s in self.states:
                st.load_state_dict(self.states[s])
            streams[s] = st
        while True:
            for s in order:
                yield streams[s].produce()


def _exit_with(pid: int, period_s: float = 1.0) -> None:
    """End this worker when the training process is gone (SIGKILL included).

    Under forkserver a worker's parent is the fork server, so PyTorch's own watchdog (which watches
    the parent) never fires, and the server waits for its children: both would outlive the run.
    """
    import threading

    def watch() -> None:
        while True:
            time.sleep(period_s)
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                os._exit(0)
            except PermissionError:  # pragma: no cover - the pid now belongs to someone else
                os._exit(0)

    threading.Thread(target=watch, name="trainer-watch", daemon=True).start()


def _passthrough(x: Any) -> Any:
    return x


class DataFeed:
    """The training process's end: batches in round-robin order, the consumed state per stream."""

    def __init__(self, spec: StreamSpec, *, num_workers: int, prefetch_factor: int = 4, mp_context: str | None = None,
                 state: dict[str, Any] | None = None) -> None:
        self.spec = spec
        S = spec.streams
        self.consumed = 0
        self.states: dict[int, dict[str, Any]] = {}
        if state is not None:
            if int(state["streams"]) != S or int(state["world"]) != spec.world or int(state["rank"]) != spec.rank:
                log.warning("data state was saved for rank %s of %s with %s streams; this run is rank %s of %s "
                            "with %s: the data streams start afresh", state["rank"], state["world"], state["streams"],
                            spec.rank, spec.world, S)
            else:
                self.consumed = int(state["consumed"])
                self.states = {int(k): v for k, v in state["per_stream"].items()}
        ds = StreamIterable(spec, self.states, self.consumed % S)
        kw: dict[str, Any] = {}
        if num_workers > 0:
            import multiprocessing as mp

            ctx = mp_context or "forkserver"  # fork after OpenMP/OpenCV threads exist can deadlock the workers
            if ctx == "forkserver":  # import the heavy modules once in the server, not once per worker
                mp.get_context(ctx).set_forkserver_preload(["torch", "services.trainer.data", "services.policy.model"])
            kw = dict(num_workers=num_workers, prefetch_factor=prefetch_factor, persistent_workers=True,
                      multiprocessing_context=mp.get_context(ctx))
        self.loader = torch.utils.data.DataLoader(ds, batch_size=None, collate_fn=_passthrough,
                                                  pin_memory=torch.cuda.is_available(), **kw)
        self._it: Iterator[dict[str, Any]] | None = None
        self.wait_s = 0.0

    def next(self) -> dict[str, Any]:
        if self._it is None:
            self._it = iter(self.loader)
        t0 = time.perf_counter()
        item = next(self._it)
        self.wait_s += time.perf_counter() - t0
        self.states[int(item["stream"])] = item.pop("state")
        self.consumed += 1
        return item

    def skipped(self) -> dict[str, int]:
        c: Counter[str] = Counter()
        for st in self.states.values():
            c.update(st.get("skipped") or {})
        return dict(c)

    def state_dict(self) -> dict[str, Any]:
        return {"consumed": self.consumed, "streams": self.spec.streams, "world": self.spec.world,
                "rank": self.spec.rank, "per_stream": {str(k): v for k, v in self.states.items()}}

    def close(self) -> None:
        self._it = None
        self.loader = None  # type: ignore[assignment]


# ---------------------------------------------------------------------- setup
def build_datasets(datasets: list[Any], shard_paths: dict[str, list[str]], cache_dir: str | None,
                   warn: WarnOnce | None = None, balance: str = "dataset") -> list[DatasetSpec]:
    """Index every shard; drop corrupt shards and frameless datasets with a counted warning.

    A dataset with ``tasks`` keeps only those tasks' episodes. ``balance="task"`` splits every
    dataset by task (see :func:`balance_by_task`). Raises ``ValueError`` when nothing usable is left
    (refused before training starts).
    """
    from services.trainer.episodes import load_index

    warn = warn or WarnOnce()
    specs: list[DatasetSpec] = []
    for dc in datasets:
        usable: list[ShardIndex] = []
        keep = set(getattr(dc, "tasks", None) or [])
        for p in shard_paths[dc.name]:
            idx = load_index(p, dc.segments, cache_dir)
            for cause, n in idx.skipped.items():
                for _ in range(n):
                    warn(cause, f"{p}: episode skipped")
            if idx.error is not None:
                warn("corrupt_shard", f"{p}: {idx.error}")
                continue
            if keep:
                idx = _only_tasks(idx, keep)
                if not idx.episodes:
                    continue  # a shard of other tasks: not an error
            if idx.anchors == 0:
                warn("empty_shard", f"{p}: no usable frames")
                continue
            usable.append(idx)
        spec = DatasetSpec(dc.name, float(dc.weight), dc.segments, usable, bool(getattr(dc, "action_loss", True)))
        if spec.frames == 0 or not usable:
            what = f" of tasks {sorted(keep)}" if keep else ""
            warn("empty_dataset", f"dataset {dc.name!r} has zero usable frames{what} ({len(shard_paths[dc.name])} shards)")
            continue
        specs.append(spec)
    if not specs:
        from services.trainer.config import ConfigError

        raise ConfigError("no dataset has usable frames: nothing to train on (see the warnings above)")
    if balance == "task":
        specs = balance_by_task(specs)
    elif balance == "base":
        specs = balance_by_task(specs, keep_first=True)
    elif balance != "dataset":
        raise ValueError(f"balance must be 'dataset', 'task' or 'base', not {balance!r}")
    return specs


def _only_tasks(idx: ShardIndex, tasks: set[str]) -> ShardIndex:
    """A copy of ``idx`` with only the episodes of ``tasks`` (episode numbers are per copy)."""
    return dataclasses.replace(idx, episodes=[e for e in idx.episodes if e.task in tasks])


def balance_by_task(specs: list[DatasetSpec], keep_first: bool = False) -> list[DatasetSpec]:
    """One dataset per (dataset, task), weighted so that each task gets its target share.

    Every task gets the same share, or with ``keep_first`` (``data.balance: base``) the share of
    the frames it has in ``specs[0]`` alone (the demonstrations). Why the latter: in session 30
    fresh clean demonstrations of two tasks, added at p = 0.15, cost a third task as much as DAgger
    corrections did; keeping the demonstrations' shares lets new data of a task take part of that
    task's share only. Inside a task the datasets that have it split its share as the paper's mixture would
    (``weight * sqrt(frames)`` of that task's frames). Why: DAgger segments exist mostly for the
    tasks the policy fails, so a dataset-level weight on them cuts the share of the tasks it already
    does well (measured in session 8: lift_box 17/20 -> 13/20). Episodes without a task name form
    the task "". Returned weights are chosen so that ``sampling_weight`` equals the target share.
    Raises ``ConfigError`` with ``keep_first`` when a dataset holds a task ``specs[0]`` lacks.
    """
    parts: dict[str, list[DatasetSpec]] = {}
    first: dict[str, int] = {}  # task -> its frames in specs[0]
    for i, s in enumerate(specs):
        by_task: dict[str, list[ShardIndex]] = {}
        for sh in s.shards:
            for t in sorted({e.task for e in sh.episodes}):
                sub = _only_tasks(sh, {t})
                if sub.anchors:
                    by_task.setdefault(t, []).append(sub)
        for t, shards in by_task.items():
            part = DatasetSpec(f"{s.name}/{t or 'untasked'}", s.weight, s.segments, shards, s.action_loss)
            parts.setdefault(t, []).append(part)
            if i == 0:
                first[t] = part.frames
    if keep_first:
        missing = sorted(t for t in parts if t not in first)
        if missing:
            from services.trainer.config import ConfigError

            raise ConfigError(f"data.balance=base: task(s) {missing} are not in the first dataset "
                             f"{specs[0].name!r}, so they have no share to keep; put the demonstrations "
                             "of every task first, or use balance=task")
    out: list[DatasetSpec] = []
    for t in sorted(parts):
        inside = np.array([p.sampling_weight for p in parts[t]], dtype=np.float64)
        target = first[t] / sum(first.values()) if keep_first else 1.0 / len(parts)
        for p, q in zip(parts[t], inside / inside.sum()):
            share = float(q) * target
            out.append(DatasetSpec(p.name, share / math.sqrt(p.frames), p.segments, p.shards, p.action_loss))
    return out


def mixture_table(specs: list[DatasetSpec]) -> list[dict[str, Any]]:
    p = mixture_probabilities(specs)
    return [{"dataset": s.name, "shards": len(s.shards), "episodes": sum(len(x.episodes) for x in s.shards),
             "frames": s.frames, "weight": s.weight, "sampling_weight": round(s.sampling_weight, 3),
             "action_loss": s.action_loss,
             "tasks": sorted({e.task for x in s.shards for e in x.episodes if e.task}),
             "probability": round(float(q), 4)} for s, q in zip(specs, p)]
