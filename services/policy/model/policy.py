"""EgoSteer: backbone + action expert (+ training-only world model), loss and sampling.

The trainer imports :func:`build_model`, :meth:`EgoSteerPolicy.compute_loss` and
:meth:`EgoSteerPolicy.vlm_loss`; the policy server imports :meth:`EgoSteerPolicy.sample_actions`.
Both feed batches made by :class:`~services.policy.model.preprocess.EgoSteerTransform`.

Batch keys (B samples, L prompt tokens, n_cam cameras, k history frames, h = 32, P patches):

=====================  =====================  ===============================================
``input_ids``          (B, L) long            prompt with placeholders, right-padded
``attention_mask``     (B, L) long            1 real token, 0 padding
``mm_token_type_ids``  (B, L) long            0 text, 2 video
``pixel_values``       (B, n_cam, P, D_p)     Qwen3-VL video patches per camera
``camera_present``     (B, n_cam) bool        camera in the prompt (absent or dropped: False)
``proprio``            (B, k, 48)             normalised state history (camera frame)
``proprio_valid``      (B, k) bool, optional  False frames get the learned mask token
``actions``            (B, h, 48)             normalised relative actions (training)
``action_mask``        (B, h) bool, optional  valid steps (episode end padding: False)
``delay``              (B,) long, optional    RTC delay; sampled U{0..train_max_delay} if absent
``future_pixels``      (B, n_cam, 3, S, S)    teacher input of frame t+h-1 (world model)
``wm_target``          (B, n_cam, HW, C)      precomputed DINOv3 features (instead of pixels)
``camera_motion``      (B, n_cam, 16)         flattened relative camera motion
``wm_camera_valid``    (B, n_cam) bool        cameras with a world-model target
``point_uv``           (B, 2) float           act point label, normalised head-camera (u, v)
``point_valid``        (B,) bool              the sample has an act point label on the image
``point_xyz``          (B, 3) float           the act point label in the camera frame c_t (m)
``head_k``             (B, 4) float           head intrinsics normalised to the image (act_point.reach)
``state_t``            (B, 48)                current state in c_t, unnormalised (act_point.reach)
``action_pos_scale``   (B, 6)                 normalised units per metre of the wrist positions (reach_fraction)
=====================  =====================  ===============================================
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
from torch import nn

from services.policy.model.action_expert import ActionExpert
from services.policy.model.backbone import BackboneOutput, EgoSteerBackbone
from services.policy.model.config import EgoSteerConfig, get_config
from services.policy.model.flow import (cfm_loss, drift_prefix, euler_sample, guided_euler_sample, rtc_noisy_inputs,
                                        sample_delay, sample_eta, slow_prefix)
from services.policy.model.locator import LocatorOutput, PointLocator
from services.policy.model.reach import backproject, reach_features
from services.policy.model.reach_prior import ReachPrior, instruction_bag, prior_loss
from services.policy.model.world_model import DinoTeacher, WorldModelExpert, world_model_loss

BACKBONE_KEYS = ("input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "camera_present", "proprio")


@dataclass
class LossOutput:
    loss: torch.Tensor  # L_CFM + w_WM L_WM (add 0.05 L_VLM from vlm_loss on co-training batches)
    cfm: torch.Tensor
    wm: torch.Tensor | None
    metrics: dict[str, float] = field(default_factory=dict)


@dataclass
class SampleOutput:
    actions: torch.Tensor  # (B, h, 48) normalised relative actions; [:, :delay] == the prefix
    delay: int
    timing_s: dict[str, float]  # backbone, denoise (seconds, synchronised on CUDA)
    point: torch.Tensor | None = None  # (B, 2) the act point the chunk was conditioned on (act_point)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class EgoSteerPolicy(nn.Module):
    def __init__(self, config: EgoSteerConfig) -> None:
        super().__init__()
        self.config = config.validate()
        self.backbone = EgoSteerBackbone(config)
        text_cfg = self.backbone.text_config
        self.action_expert = ActionExpert(config, text_cfg)
        self.world_model = WorldModelExpert(config, text_cfg) if config.world_model.enabled else None
        ap = config.act_point
        # log depth (m) of every head-camera cell, read at the pointer's cell (act_point.reach)
        self.point_depth = nn.Linear(config.backbone.hidden_size, 1) if ap.enabled and ap.reach else None
        # sub-cell offset (cell units) of the point in every head-camera cell (act_point.offset);
        # zero at first, so a checkpoint that gains it points at its best cell's centre
        self.point_offset = nn.Linear(config.backbone.hidden_size, 2) if ap.enabled and ap.offset else None
        if self.point_offset is not None:
            nn.init.zeros_(self.point_offset.weight)
            nn.init.zeros_(self.point_offset.bias)
        # d(log depth) / d(offset in cell units) of every cell (act_point.depth_slope); zero at first
        self.point_depth_slope = (nn.Linear(config.backbone.hidden_size, 2)
                                  if ap.enabled and ap.reach and ap.depth_slope else None)
        if self.point_depth_slope is not None:
            nn.init.zeros_(self.point_depth_slope.weight)
            nn.init.zeros_(self.point_depth_slope.bias)
        # a chunk from the reach and the instruction alone, which the flow adds to (act_point.reach_prior)
        self.reach_prior = self._new_reach_prior() if ap.reach_prior else None
        # a convolutional point locator on the head frame, in place of the pointer (act_point.locator)
        self.locator = self._new_locator() if ap.locator else None

    def _new_locator(self) -> PointLocator:
        ap, i = self.config.act_point, self.config.inputs
        return PointLocator(self.config.backbone.hidden_size, (i.image_height, i.image_width), tuple(ap.locator_channels),
                            depth_input=ap.locator_depth)

    def enable_locator(self, depth: bool = False, fresh: bool = False) -> PointLocator:
        """Give a loaded checkpoint a point locator (untrained: fit it before serving); the config
        records it, so a saved checkpoint rebuilds it, and the transform then writes ``head_image``
        (and ``head_depth`` with ``depth``: a locator that reads the head camera's depth).
        ``fresh``: replace a locator the checkpoint has with a new one (e.g. one with a depth input)."""
        if not self.config.act_point.reach:
            raise ValueError("act_point.locator gives the reach its point and depth: this checkpoint has no act_point.reach")
        if self.locator is not None and not fresh and bool(depth) != self.locator.depth_input:
            raise ValueError(f"this checkpoint's locator has depth_input={self.locator.depth_input}: "
                             f"pass fresh=True to replace it with one with depth_input={bool(depth)}")
        if self.locator is None or fresh:
            self.config.act_point.locator = True
            self.config.act_point.locator_depth = bool(depth)
            self.config.validate()
            w = self.action_expert.action_in.weight
            self.locator = self._new_locator().to(w.device).train(self.training)
        return self.locator

    def locate(self, batch: dict[str, torch.Tensor], instruction: torch.Tensor | None = None) -> LocatorOutput:
        """The locator's scores, offsets and depths on the batch's ``head_image`` (the transform writes it);
        ``instruction``: the batch's :meth:`instruction_features`, where the caller has them already."""
        if self.locator is None:
            raise ValueError("this checkpoint has no point locator (act_point.locator is false)")
        if "head_image" not in batch:
            raise KeyError("act_point.locator reads 'head_image' (the transform writes it when act_point.locator is set)")
        depth = None
        if self.locator.depth_input:
            if "head_depth" not in batch:
                raise KeyError("act_point.locator_depth reads 'head_depth' (the transform writes it when it is set)")
            depth = batch["head_depth"].to(self.device)
        text = self.instruction_features(batch) if instruction is None else instruction
        return self.locator(batch["head_image"].to(self.device), text, depth)

    def located_point(self, batch: dict[str, torch.Tensor], uv: torch.Tensor | None = None,
                      instruction: torch.Tensor | None = None, hint: torch.Tensor | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor, LocatorOutput]:
        """((B, 2) the locator's point, or ``uv`` where given; (B,) the locator's depth (m) there; its output);
        samples without a head camera get the image centre. ``hint`` (B, 2): the previous frame's point,
        which the choice follows by ``act_point.locator_track_px`` (:meth:`PointLocator.point`)."""
        out = self.locate(batch, instruction)
        est = (self.locator.point(out, hint, self.config.act_point.locator_track_px).detach() if uv is None
               else uv.to(self.device, torch.float32))
        has_head = batch["camera_present"].to(self.device).bool()[:, list(self.config.inputs.cameras).index("head")]
        est = torch.where(has_head[:, None], est, torch.full_like(est, 0.5))
        return est, self.locator.log_depth_at(out, est).detach().exp(), out

    def _new_reach_prior(self) -> ReachPrior:
        ap, i = self.config.act_point, self.config.inputs
        return ReachPrior(self.config.backbone.hidden_size, i.chunk_horizon, i.action_dim, ap.reach_prior_hidden,
                          ap.reach_prior_layers, ap.reach_prior_dropout)

    def enable_reach_prior(self) -> ReachPrior:
        """Give a loaded checkpoint a reach prior (output at zero, so its chunks are unchanged until it
        trains); the config records it, so a saved checkpoint rebuilds it."""
        if not self.config.act_point.reach:
            raise ValueError("act_point.reach_prior maps the reach to a chunk: this checkpoint has no act_point.reach")
        if self.reach_prior is None:
            self.config.act_point.reach_prior = True
            self.config.validate()
            w = self.action_expert.action_in.weight
            self.reach_prior = self._new_reach_prior().to(w.device, w.dtype).train(self.training)
        return self.reach_prior

    def instruction_features(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, D) the reach prior's view of the prompt: the mean token embedding of the instruction
        (:func:`~services.policy.model.reach_prior.instruction_bag`), no gradient into the backbone."""
        ids = batch["input_ids"].to(self.device)
        with torch.no_grad():
            emb = self.backbone.embed_tokens(ids)
        return instruction_bag(emb, ids, batch["attention_mask"].to(self.device), self.config.backbone.proprio_token_id)

    def prior_of(self, reach: torch.Tensor | None, instruction: torch.Tensor | None) -> torch.Tensor | None:
        """(B, h, A) the reach prior's chunk, or None without ``act_point.reach_prior``."""
        if self.reach_prior is None:
            return None
        if reach is None or instruction is None:
            raise ValueError("the reach prior needs the reach features and the instruction features")
        return self.reach_prior(reach, instruction).float()

    # ------------------------------------------------------------------ shared
    @property
    def device(self) -> torch.device:
        return self.backbone.proprio_mask_token.device

    def encode(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> BackboneOutput:
        """The backbone pass whose KV cache every expert (and every denoising step) reuses."""
        missing = [k for k in BACKBONE_KEYS if k not in batch]
        if missing:
            raise KeyError(f"batch lacks {missing}")
        return self.backbone(
            **{k: batch[k] for k in BACKBONE_KEYS},
            proprio_valid=batch.get("proprio_valid"),
            generator=generator,
            return_hidden=self.config.act_point.enabled,
        )

    # ------------------------------------------------------------------ act point
    @property
    def point_grid(self) -> tuple[int, int]:
        """(rows, cols) of the merged-token grid of one frame (the pointer's cells)."""
        i, b = self.config.inputs, self.config.backbone
        unit = b.patch_size * b.spatial_merge_size
        return i.image_height // unit, i.image_width // unit

    def _head_tokens(self, kv: BackboneOutput, batch: dict[str, torch.Tensor]
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(query (B, D): the prompt's last state, keys (B, n, D): the head camera's current-frame
        merged tokens, has_head (B,)); samples without a head camera get arbitrary keys."""
        if kv.hidden_states is None or self.backbone.point_head is None:
            raise ValueError("act point needs the backbone's hidden states and its pointer head")
        cfg = self.config
        ids = batch["input_ids"].to(self.device)
        present = batch["camera_present"].to(self.device).bool()
        rows, cols = self.point_grid
        n = rows * cols
        groups = cfg.inputs.history_frames // cfg.backbone.temporal_patch_size
        c = list(cfg.inputs.cameras).index("head")
        # the head camera's last group starts after the video tokens of the present cameras before it
        start = present[:, :c].sum(1) * groups * n + (groups - 1) * n
        is_vid = ids == cfg.backbone.video_token_id
        order = torch.argsort((~is_vid).to(torch.int8), dim=1, stable=True)  # video positions first
        pos = order.gather(1, start[:, None] + torch.arange(n, device=ids.device)[None])  # (B, n)
        h = kv.hidden_states
        B = h.shape[0]
        last = kv.key_mask.long().sum(1) - 1
        query = h[torch.arange(B, device=h.device), last]
        has_head = present[:, c]
        pos = torch.where(has_head[:, None], pos, torch.zeros_like(pos))  # any real position; masked below
        keys = h[torch.arange(B, device=h.device)[:, None], pos]
        return query, keys, has_head

    def point_logits(self, kv: BackboneOutput, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, rows*cols) pointer scores over the head camera's current-frame tokens, queried by the
        prompt's last token (which has seen the frames, the state and the instruction), and (B,) whether
        the sample has a head camera at all (without one its scores are zeros: no point to find)."""
        logits, has_head, _ = self._head_scores(kv, batch)
        return logits, has_head

    def _head_scores(self, kv: BackboneOutput, batch: dict[str, torch.Tensor]
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(pointer logits, has_head, the head tokens they score) of :meth:`point_logits`."""
        query, keys, has_head = self._head_tokens(kv, batch)
        logits = self.backbone.point_head(query, keys).float().masked_fill(~has_head[:, None], 0.0)
        return logits, has_head, keys

    def act_point(self, kv: BackboneOutput, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(pointer logits, (B, 2) estimated point; the image centre for samples without a head camera)."""
        return self._pointer(kv, batch)[:2]

    def _pointer(self, kv: BackboneOutput, batch: dict[str, torch.Tensor]
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(logits, estimated point, (B, n) log depth of every cell or None without ``act_point.reach``)."""
        return self._pointer_keys(kv, batch)[:3]

    def _pointer_keys(self, kv: BackboneOutput, batch: dict[str, torch.Tensor]
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """:meth:`_pointer` and the (B, n, D) head-camera tokens it scored."""
        logits, has_head, keys = self._head_scores(kv, batch)
        est = self.point_estimate(logits.detach(), keys.detach())
        est = torch.where(has_head[:, None], est, torch.full_like(est, 0.5))
        log_depth = self.point_depth(keys).squeeze(-1).float() if self.point_depth is not None else None
        return logits, est, log_depth, keys

    def depth_slopes(self, keys: torch.Tensor) -> torch.Tensor | None:
        """(B, n, 2) slope of log depth across every cell (``act_point.depth_slope``), else None."""
        return self.point_depth_slope(keys).float() if self.point_depth_slope is not None else None

    def point_log_depth(self, uv: torch.Tensor, log_depth: torch.Tensor, slope: torch.Tensor | None = None
                        ) -> torch.Tensor:
        """(B,) log depth at normalised points ``uv`` (B, 2): their cell's, plus the cell's slope times
        the point's offset from the cell's centre where ``slope`` (B, n, 2) is given."""
        cell = self.point_cell(uv)
        d = log_depth.gather(1, cell[:, None]).squeeze(1)
        if slope is None:
            return d
        off = (uv.float() - self.cell_centres(cell)) / self._cell_size(uv.float())
        g = slope.gather(1, cell[:, None, None].expand(-1, 1, 2)).squeeze(1)
        return d + (g * off).sum(-1)

    def reach_of(self, uv: torch.Tensor, log_depth: torch.Tensor, batch: dict[str, torch.Tensor],
                 xyz: torch.Tensor | None = None, slope: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 14) reach features of normalised points ``uv`` (B, 2) at the depth the head predicts for
        them (:meth:`point_log_depth`), or of camera-frame points ``xyz`` (B, 3) where given (rows with
        NaN fall back)."""
        depth = self.point_log_depth(uv, log_depth.detach(), None if slope is None else slope.detach()).exp()
        return self._reach_at(uv, depth, batch, xyz)

    def _reach_at(self, uv: torch.Tensor, depth: torch.Tensor, batch: dict[str, torch.Tensor],
                  xyz: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 14) reach features of normalised points ``uv`` (B, 2) at depths ``depth`` (B,) in m, or of
        camera-frame points ``xyz`` (B, 3) where given and finite."""
        missing = [k for k in ("head_k", "state_t") if k not in batch]
        if missing:
            raise KeyError(f"act_point.reach needs {missing} in the batch (the transform writes them)")
        head_k = batch["head_k"].to(self.device).float()
        known = head_k[:, 0] > 0  # no head camera: no point to reach for, the features are zero
        p = backproject(uv, depth, torch.where(known[:, None], head_k, torch.ones_like(head_k)))
        if xyz is not None:
            p = torch.where(torch.isfinite(xyz).all(1, keepdim=True), xyz.float(), p)
        ap = self.config.act_point
        feats = reach_features(p, batch["state_t"].to(self.device), ap.reach_scale_m, ap.reach_site)
        return torch.where(known[:, None], feats, torch.zeros_like(feats))

    def _pos_scale(self, batch: dict[str, torch.Tensor]) -> torch.Tensor | None:
        """(B, 6) ``action_pos_scale`` of the batch with ``act_point.reach_fraction``, else None."""
        if not self.config.act_point.reach_fraction:
            return None
        if "action_pos_scale" not in batch:
            raise KeyError("act_point.reach_fraction needs 'action_pos_scale' in the batch (the transform writes it)")
        return batch["action_pos_scale"].to(self.device).float()

    def cell_centres(self, cells: torch.Tensor) -> torch.Tensor:
        """(B, 2) normalised image coordinates of the centres of cells (B,)."""
        rows, cols = self.point_grid
        return torch.stack([((cells % cols).float() + 0.5) / cols, ((cells // cols).float() + 0.5) / rows], dim=1)

    def _cell_size(self, like: torch.Tensor) -> torch.Tensor:
        """(2,) one cell's width and height in normalised image coordinates."""
        rows, cols = self.point_grid
        return like.new_tensor([1.0 / cols, 1.0 / rows])

    def point_cell(self, uv: torch.Tensor) -> torch.Tensor:
        """(B,) index of the grid cell that holds each normalised point."""
        rows, cols = self.point_grid
        c = (uv[:, 0] * cols).long().clamp(0, cols - 1)
        r = (uv[:, 1] * rows).long().clamp(0, rows - 1)
        return r * cols + c

    def point_estimate(self, logits: torch.Tensor, keys: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 2) normalised point: the best cell refined by a soft-argmax over its 3x3 neighbourhood
        (a plain soft-argmax would average two look-alike objects into the empty space between), or,
        with ``act_point.offset`` and the cells' tokens ``keys`` (B, n, D), by the best cell's offset."""
        rows, cols = self.point_grid
        best = logits.argmax(1)
        if self.point_offset is not None and keys is not None:
            off = self.point_offset(keys[torch.arange(keys.shape[0], device=keys.device), best]).float()
            return self.cell_centres(best) + off * self._cell_size(off)
        r = torch.arange(rows, device=logits.device).repeat_interleave(cols)
        c = torch.arange(cols, device=logits.device).repeat(rows)
        near = ((r[None] - (best // cols)[:, None]).abs() <= 1) & ((c[None] - (best % cols)[:, None]).abs() <= 1)
        p = torch.softmax(logits.masked_fill(~near, float("-inf")), dim=1)
        return p @ self.cell_centres(torch.arange(rows * cols, device=logits.device))

    def parameter_counts(self) -> dict[str, int]:
        n = lambda m: sum(p.numel() for p in m.parameters()) if m is not None else 0  # noqa: E731
        return {
            "backbone": n(self.backbone),
            "backbone_vision": n(self.backbone.qwen.visual),
            "action_expert": n(self.action_expert),
            "world_model": n(self.world_model),
        }

    # ------------------------------------------------------------------ training
    def compute_loss(
        self,
        batch: dict[str, torch.Tensor],
        *,
        teacher: DinoTeacher | None = None,
        generator: torch.Generator | None = None,
    ) -> LossOutput:
        """L_CFM (four eta per sample, RTC prefix out of the loss) + L_WM when targets are given.

        World-model targets come from ``wm_target`` or, with a ``teacher``, from ``future_pixels``.
        Dropout (proprio mask, and the chest camera in the transform) follows ``self.training``.
        """
        if "actions" not in batch:
            raise KeyError("compute_loss needs 'actions'")
        fcfg = self.config.flow
        kv = self.encode(batch, generator)
        actions = batch["actions"].to(self.device)
        B, h, A = actions.shape
        delay = batch.get("delay")
        if delay is None:
            delay = sample_delay(B, fcfg.train_max_delay, device=actions.device, generator=generator)
        delay = delay.to(actions.device).long()
        point, reach, l_point, point_metrics = self._training_point(kv, batch, generator)
        prior = self.prior_of(reach, self.instruction_features(batch)) if self.reach_prior is not None else None
        l_cfm = self.expert_cfm_loss(kv, actions, delay, point, reach, self._pos_scale(batch), batch.get("action_mask"),
                                     batch.get("action_hold"), generator, prior=prior)
        l_prior = None if prior is None else prior_loss(prior, actions, batch.get("action_mask"))

        l_wm = None
        if self.world_model is not None:
            target = batch.get("wm_target")
            if target is None and teacher is not None and "future_pixels" in batch:
                fp = batch["future_pixels"]
                feats = teacher(fp.reshape(-1, *fp.shape[2:]))
                target = feats.reshape(fp.shape[0], fp.shape[1], *feats.shape[1:])
            if target is not None:
                if "camera_motion" not in batch:
                    raise KeyError("world-model targets need 'camera_motion'")
                valid = batch.get("wm_camera_valid")
                pred = self.world_model(actions, batch["camera_motion"].to(self.device), kv, valid)
                l_wm = world_model_loss(pred, target.to(pred.device), valid, self.config.world_model.loss_reduction)
        total = l_cfm if l_wm is None else l_cfm + self.config.world_model.loss_weight * l_wm
        if l_point is not None:
            total = total + l_point
        if l_prior is not None:
            total = total + self.config.act_point.reach_prior_loss_weight * l_prior
        metrics = {"loss/cfm": float(l_cfm.detach()), **point_metrics}
        if l_prior is not None:
            metrics["loss/reach_prior"] = float(l_prior.detach())
        if l_wm is not None:
            metrics["loss/wm"] = float(l_wm.detach())
        metrics["delay/mean"] = float(delay.float().mean())
        return LossOutput(loss=total, cfm=l_cfm, wm=l_wm, metrics=metrics)

    def expert_cfm_loss(self, kv: BackboneOutput, actions: torch.Tensor, delay: torch.Tensor,
                        point: torch.Tensor | None, reach: torch.Tensor | None, pos_scale: torch.Tensor | None,
                        mask: torch.Tensor | None = None, action_hold: torch.Tensor | None = None,
                        generator: torch.Generator | None = None, prior: torch.Tensor | None = None) -> torch.Tensor:
        """L_CFM of the action expert alone on a backbone pass ``kv``: ``num_noise_samples`` draws per
        sample, the RTC prefix of ``delay`` steps clean and out of the loss. Separate from
        :meth:`compute_loss` so that the expert can train on a cached prefix (``benchmarks/expert_refit.py``).
        With a reach ``prior`` (B, h, A) the flow models the residual ``actions - prior`` (prior detached)."""
        fcfg = self.config.flow
        if prior is not None:
            actions = actions - prior.detach().to(actions)
        n = fcfg.num_noise_samples
        B = actions.shape[0]
        kv_n = kv.repeat_interleave(n)
        a_n = actions.repeat_interleave(n, dim=0)
        d_n = delay.repeat_interleave(n, dim=0)
        noise = torch.randn(a_n.shape, device=a_n.device, generator=generator, dtype=a_n.dtype)
        eta = sample_eta((B * n,), fcfg, device=a_n.device, generator=generator).to(a_n.dtype)
        x, eta_tok, suffix = rtc_noisy_inputs(a_n, noise, eta, d_n)
        rep = lambda t: None if t is None else t.repeat_interleave(n, dim=0)  # noqa: E731
        if fcfg.slow_prefix_p > 0 and self.training:
            if action_hold is None:
                raise KeyError("flow.slow_prefix_p needs 'action_hold' in the batch (this config's transform adds it)")
            x = slow_prefix(x, ~suffix, rep(action_hold.to(x.device, x.dtype)), fcfg.slow_prefix_p, generator)
        pos_scale = rep(pos_scale)
        if fcfg.prefix_drift_p > 0 and self.training:
            x = drift_prefix(x, ~suffix, pos_scale, fcfg.prefix_drift_p, fcfg.prefix_drift_m, generator)
        v = self.action_expert(x, eta_tok, kv_n, rep(point), rep(reach), pos_scale)
        mask_n = rep(mask.to(a_n.device)) if mask is not None else None
        return cfm_loss(v, a_n, noise, suffix, mask_n, self._cfm_dim_weights())

    def _cfm_dim_weights(self) -> torch.Tensor | None:
        w = self.config.flow.wrist_pos_weight
        if w == 1.0:
            return None
        from shared.layout import HAND_SLICES

        d = torch.ones(self.config.inputs.action_dim, device=self.device)
        for hs in HAND_SLICES.values():
            d[hs.wrist_pos] = w
        return d

    def _training_point(self, kv: BackboneOutput, batch: dict[str, torch.Tensor], generator: torch.Generator | None
                        ) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None, dict[str, float]]:
        """(point to condition on, its reach features or None, weighted pointer (+ depth) loss or None, metrics)
        of a training batch. With probability ``teacher_p`` a labelled sample is conditioned on its
        label (the exact 3-D point for the reach), otherwise on the policy's own estimate."""
        ap = self.config.act_point
        if not ap.enabled:
            return None, None, None, {}
        logits, est, log_depth, keys = self._pointer_keys(kv, batch)
        slope = self.depth_slopes(keys)
        if "point_uv" not in batch:
            reach = self.reach_of(est, log_depth, batch, slope=slope) if log_depth is not None else None
            return est, reach, None, {}
        uv = batch["point_uv"].to(self.device).float()
        valid = batch["point_valid"].to(self.device).bool()
        teach = valid & (torch.rand(valid.shape, device=self.device, generator=generator) < ap.teacher_p)
        loc = self.located_point(batch) if self.locator is not None else None
        point = torch.where(teach[:, None], uv, est if loc is None else loc[0])
        reach = None
        if log_depth is not None:
            if "point_xyz" not in batch:
                raise KeyError("act_point.reach trains on 'point_xyz' (the transform writes it)")
            xyz = torch.where(teach[:, None], batch["point_xyz"].to(self.device).float(), float("nan"))
            if loc is None:
                reach = self.reach_of(point, log_depth, batch, xyz, slope)
            else:  # the locator's depth at the locator's point (taught rows: the exact point)
                reach = self._reach_at(point, loc[1], batch, xyz)
        if not bool(valid.any()):
            return point, reach, None, {}
        target = self.point_cell(uv[valid])
        ce = torch.nn.functional.cross_entropy(logits[valid], target)
        loss = ap.loss_weight * ce
        acc = (logits[valid].argmax(1) == target).float().mean()
        err = (est[valid] - uv[valid]).detach().norm(dim=1).mean()
        metrics = {"loss/act_point": float(ce.detach()), "act_point/acc": float(acc), "act_point/err": float(err)}
        if self.point_offset is not None:  # regressed at the labelled cell, whatever the pointer chose
            at = keys[valid].gather(1, target[:, None, None].expand(-1, 1, keys.shape[-1])).squeeze(1)
            pred = self.point_offset(at)
            want = (uv[valid] - self.cell_centres(target)) / self._cell_size(uv)
            l_off = (pred.float() - want).abs().mean()
            loss = loss + ap.offset_loss_weight * l_off
            metrics["loss/act_offset"] = float(l_off.detach())
        if log_depth is not None:
            z = batch["point_xyz"].to(self.device).float()[valid, 2].clamp_min(1e-3)
            # at the label itself: its cell's depth, plus the slope times where in the cell it lies
            pred = self.point_log_depth(uv[valid], log_depth[valid], None if slope is None else slope[valid])
            l_depth = (pred - z.log()).abs().mean()
            loss = loss + ap.depth_loss_weight * l_depth
            metrics["loss/act_depth"] = float(l_depth.detach())
        if loc is not None:
            z = batch["point_xyz"].to(self.device).float()[valid, 2]
            l_loc, m_loc = self.locator.loss(
                LocatorOutput(loc[2].logits[valid], loc[2].offset[valid], loc[2].log_depth[valid]), uv[valid], z,
                ap.depth_loss_weight)
            loss = loss + ap.locator_loss_weight * l_loc
            metrics.update(m_loc)
        return point, reach, loss, metrics

    def vlm_loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Next-token loss on a VLM co-training batch (``input_ids``, ``attention_mask``, ``labels``,
        optional ``pixel_values``, ``image_grid_thw``, ``mm_token_type_ids``); weight it by
        ``config.vlm_loss_weight`` (0.05)."""
        return self.vlm_losses(batch)[0]

    def vlm_losses(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(next-token loss, pointer loss or None: no head or no point answers) of one co-training batch;
        the batch may carry ``point_index`` (see :meth:`EgoSteerBackbone.vlm_losses`)."""
        return self.backbone.vlm_losses(
            batch["input_ids"], batch["attention_mask"], batch["labels"],
            batch.get("pixel_values"), batch.get("image_grid_thw"), batch.get("mm_token_type_ids"),
            batch.get("point_index"),
        )

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def sample_actions(
        self,
        batch: dict[str, torch.Tensor],
        *,
        prefix: torch.Tensor | None = None,
        delay: int = 0,
        num_steps: int | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        noise_scale: float | None = None,
        point: torch.Tensor | None = None,
        guide: tuple[torch.Tensor, torch.Tensor] | None = None,
        max_guidance: float = 5.0,
        point_hint: torch.Tensor | None = None,
    ) -> SampleOutput:
        """Euler-integrate a chunk conditioned on a committed prefix of ``delay`` normalised actions.

        The backbone runs once; every denoising step reuses its KV cache. The world model is never
        run here. ``delay`` beyond the trained maximum is refused (the model never saw it).
        ``noise_scale`` (default: the config's ``inference_noise_scale``) scales a drawn ``noise``;
        an explicit ``noise`` is used as given. ``point`` (B, 2) replaces the act point the pointer
        would choose (``act_point`` checkpoints only). ``guide`` = (target (B, h, A) normalised
        actions, weights (h,)) samples the unconditioned chunk guided toward the earlier plan instead
        (inference-time RTC, :func:`~services.policy.model.flow.guided_euler_sample`; ``delay`` must be 0).
        ``point_hint`` (B, 2): the locator's point on the previous chunk, which its choice follows
        (``act_point.locator_track_px``; ignored without a locator or a track).
        """
        fcfg, h, A = self.config.flow, self.config.inputs.chunk_horizon, self.config.inputs.action_dim
        max_d = max(fcfg.train_max_delay, 0)
        if delay < 0 or delay > max_d:
            raise ValueError(f"delay {delay} outside what this checkpoint was trained for [0, {max_d}]")
        steps = num_steps or fcfg.num_inference_steps
        dev = self.device
        _sync(dev)
        t0 = time.perf_counter()
        kv = self.encode({k: v.to(dev) for k, v in batch.items() if isinstance(v, torch.Tensor)})
        _sync(dev)
        t1 = time.perf_counter()
        B = kv.batch_size
        if point is not None and not self.config.act_point.enabled:
            raise ValueError("this checkpoint has no act point (act_point.enabled is false)")
        reach = None
        # the locator and the prior read the same instruction features: computed once per request
        instr = self.instruction_features(batch) if self.locator is not None or self.reach_prior is not None else None
        if self.config.act_point.enabled:
            given = None if point is None else point.to(dev, torch.float32).reshape(-1, 2).expand(B, 2)
            if self.locator is not None:  # the locator's point and depth, or its depth at a given point
                hint = None if point_hint is None else point_hint.to(dev, torch.float32).reshape(-1, 2).expand(B, 2)
                point, depth, _ = self.located_point(batch, given, instr, hint)
                reach = self._reach_at(point, depth, batch)
            else:
                _, est, log_depth, keys = self._pointer_keys(kv, batch)
                point = est if given is None else given
                if log_depth is not None:
                    reach = self.reach_of(point, log_depth, batch, slope=self.depth_slopes(keys))
        prior = self.prior_of(reach, instr) if self.reach_prior is not None else None
        dtype = self.action_expert.action_in.weight.dtype
        if noise is None:
            noise = fcfg.noise_scale(noise_scale) * torch.randn((B, h, A), device=dev, generator=generator, dtype=torch.float32)
        noise = noise.to(dev, torch.float32)
        if prefix is not None:
            prefix = prefix.to(dev, torch.float32)
            if prefix.ndim == 2:
                prefix = prefix[None].expand(B, -1, -1)
        committed = prefix
        if prefix is not None and prior is not None:  # the flow samples the residual: so is its prefix
            n = min(prefix.shape[1], h)
            prefix = prefix[:, :n] - prior[:, :n]

        pos_scale = self._pos_scale(batch)

        def velocity(x: torch.Tensor, eta: torch.Tensor) -> torch.Tensor:
            return self.action_expert(x.to(dtype), eta.to(dtype), kv, point, reach, pos_scale).float()

        flow_scale = self.config.act_point.reach_prior_flow_scale if prior is not None else 1.0
        if flow_scale == 0.0:  # the prior alone: no flow to integrate
            out = torch.zeros_like(noise)
        elif guide is not None:
            if delay:
                raise ValueError("guided sampling is unconditioned: pass delay 0 and the prefix in the guide target")
            target = guide[0].to(dev, torch.float32)
            out = guided_euler_sample(velocity, noise, target if prior is None else target - prior, guide[1].to(dev),
                                      steps, max_guidance)
        else:
            out = euler_sample(velocity, noise, prefix, delay, steps)
        if prior is not None:
            out = prior + flow_scale * out
            if delay:  # exactly the committed actions, not their round trip through the residual
                out[:, :delay] = committed[:, :delay].to(out.dtype)
        _sync(dev)
        t2 = time.perf_counter()
        return SampleOutput(actions=out, delay=delay, timing_s={"backbone": t1 - t0, "denoise": t2 - t1}, point=point)


def build_model(
    config: EgoSteerConfig | str,
    *,
    device: str | torch.device | None = None,
    dtype: torch.dtype | None = None,
    backbone_weights: str | None = None,
    seed: int | None = None,
) -> EgoSteerPolicy:
    """Build a policy from a config or a registered name (``egosteer-2b``, ``egosteer-tiny``).

    ``device="meta"`` builds with no memory (parameter counts, sharding plans). ``backbone_weights``
    is a local Qwen3-VL directory; nothing is downloaded.
    """
    cfg = get_config(config) if isinstance(config, str) else config.validate()
    if seed is not None:
        torch.manual_seed(seed)
    if device is not None and torch.device(device).type == "meta":
        with torch.device("meta"):
            model = EgoSteerPolicy(cfg)
    else:
        model = EgoSteerPolicy(cfg)
        if device is not None:
            model = model.to(device)
    if backbone_weights is not None:
        from services.policy.model.backbone import load_qwen_weights

        load_qwen_weights(model.backbone, backbone_weights)
    if dtype is not None:
        model = model.to(dtype)
    return model
