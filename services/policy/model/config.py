"""Dataclass configurations of the EgoSteer model, with a registry of named sizes.

Why dataclasses and not transformers configs: the trainer, the policy server and the checkpoint all
need one plain, JSON-serialisable description of the whole model (backbone, experts, flow, inputs),
and the Qwen3-VL / DINOv3 configs are derived from it in one place (:meth:`BackboneConfig.qwen_config`).

Named configurations (paper appendix C, DESIGN.md section 5):

- ``egosteer-2b``: Qwen3-VL-2B backbone (28 text layers, hidden 2048, 8 KV heads of 128), a 14-layer
  1024-wide DiT action expert reading backbone layer 2l, a 4-layer 1024-wide world model reading
  backbone layer 7l, DINOv3 ViT-L/16 targets at 384x384 (24x24x1024, 144 queries).
- ``egosteer-tiny``: the same structure small enough to train and serve on a 2-core CPU.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any

from shared.layout import CHUNK_HORIZON, CONTROL_HZ, STATE_DIM

#: Placeholder and control tokens the input pipeline needs in every tokenizer (Qwen's own names).
SPECIAL_TOKENS: tuple[str, ...] = (
    "<|endoftext|>",  # padding
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
    "<|proprio_pad|>",  # ours: one continuous proprio token per history frame
)
PAD_TOKEN = "<|endoftext|>"
VIDEO_TOKEN = "<|video_pad|>"
IMAGE_TOKEN = "<|image_pad|>"
VISION_START_TOKEN = "<|vision_start|>"
VISION_END_TOKEN = "<|vision_end|>"
PROPRIO_TOKEN = "<|proprio_pad|>"


@dataclass
class InputConfig:
    """What the model sees and how raw observations become tensors (shared by trainer and server)."""

    cameras: tuple[str, ...] = ("head", "chest")
    image_height: int = 384
    image_width: int = 384
    history_frames: int = 6  # image and proprio history, k
    history_fps: float = 1.0  # 6 frames at 1 FPS: a 5 s window
    source_fps: float = CONTROL_HZ  # rate of the episode frames the history is sampled from
    chunk_horizon: int = CHUNK_HORIZON
    action_dim: int = STATE_DIM
    max_instruction_tokens: int = 128  # context budget for the instruction text
    drop_camera: str | None = "chest"  # camera dropped with ``drop_camera_p`` in training
    drop_camera_p: float = 0.5
    color_jitter: float = 0.2  # brightness/contrast/saturation amplitude in training (0 = off)
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)  # Qwen3-VL image processor
    image_std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    chat_template: bool = True  # wrap the prompt in <|im_start|>user ... <|im_end|>
    #: training only: with probability ``state_jitter_p`` both wrists' positions in the state history
    #: are moved by one offset ~ N(0, state_jitter_m^2) per axis and hand, the chunk's absolute
    #: targets kept, so the relative actions (and the reach) must make up the offset. Why: the expert
    #: followed the reach by a fraction (lam 0.1-0.3) and planned half the demonstrated descent; seen
    #: off its path, a policy learns to go to where the demonstration went, not to move as it moved.
    state_jitter_m: float = 0.0
    state_jitter_p: float = 0.0


@dataclass
class BackboneConfig:
    """Qwen3-VL sizes (text and vision tower) plus the proprio encoder."""

    vocab_size: int = 151936
    hidden_size: int = 2048
    intermediate_size: int = 6144
    num_hidden_layers: int = 28
    num_attention_heads: int = 16
    num_key_value_heads: int = 8
    head_dim: int = 128
    rope_theta: float = 5_000_000.0
    mrope_section: tuple[int, int, int] = (24, 20, 20)
    max_position_embeddings: int = 262144
    rms_norm_eps: float = 1e-6
    tie_word_embeddings: bool = True
    # vision tower
    vision_depth: int = 24
    vision_hidden_size: int = 1024
    vision_intermediate_size: int = 4096
    vision_num_heads: int = 16
    patch_size: int = 16
    spatial_merge_size: int = 2
    temporal_patch_size: int = 2
    num_position_embeddings: int = 2304
    deepstack_visual_indexes: tuple[int, ...] = (5, 11, 17)
    # special token ids; resolved from the tokenizer for tiny configs (see tokenizer.py)
    pad_token_id: int = 151643
    image_token_id: int = 151655
    video_token_id: int = 151656
    vision_start_token_id: int = 151652
    vision_end_token_id: int = 151653
    proprio_token_id: int = 151669  # added to Qwen's tokenizer (first free id) when loading it
    # proprio history encoder: 2-layer MLP, each frame masked by a learned token with this p in
    # training; p >= 1 masks every frame in training and inference alike: the backbone never sees the
    # state (the action expert still gets the reach, which is built from it). Why: a policy cloned
    # with the state history copies it (benchmarks/README.md, session 37)
    proprio_mask_p: float = 0.75
    # >0: a pointer head of this width (query: the hidden state where an answer starts; keys: the image
    # tokens), trained on the co-training data's point answers (backbone.vlm_losses). Training only;
    # 0 (the default) builds no head, so released and older checkpoints load unchanged.
    point_head_dim: int = 0
    attn_implementation: str = "sdpa"

    def qwen_config(self) -> Any:
        """The transformers ``Qwen3VLConfig`` these numbers describe (no download)."""
        from transformers import Qwen3VLConfig

        text = dict(
            vocab_size=self.vocab_size,
            hidden_size=self.hidden_size,
            intermediate_size=self.intermediate_size,
            num_hidden_layers=self.num_hidden_layers,
            num_attention_heads=self.num_attention_heads,
            num_key_value_heads=self.num_key_value_heads,
            head_dim=self.head_dim,
            max_position_embeddings=self.max_position_embeddings,
            rms_norm_eps=self.rms_norm_eps,
            pad_token_id=self.pad_token_id,
            rope_parameters=dict(
                rope_type="default",
                rope_theta=self.rope_theta,
                mrope_section=list(self.mrope_section),
                mrope_interleaved=True,
            ),
            tie_word_embeddings=self.tie_word_embeddings,
        )
        vision = dict(
            depth=self.vision_depth,
            hidden_size=self.vision_hidden_size,
            intermediate_size=self.vision_intermediate_size,
            num_heads=self.vision_num_heads,
            patch_size=self.patch_size,
            spatial_merge_size=self.spatial_merge_size,
            temporal_patch_size=self.temporal_patch_size,
            out_hidden_size=self.hidden_size,
            num_position_embeddings=self.num_position_embeddings,
            deepstack_visual_indexes=list(self.deepstack_visual_indexes),
        )
        cfg = Qwen3VLConfig(
            text_config=text,
            vision_config=vision,
            image_token_id=self.image_token_id,
            video_token_id=self.video_token_id,
            vision_start_token_id=self.vision_start_token_id,
            vision_end_token_id=self.vision_end_token_id,
            tie_word_embeddings=self.tie_word_embeddings,
        )
        cfg._attn_implementation = self.attn_implementation
        cfg.text_config._attn_implementation = self.attn_implementation
        cfg.vision_config._attn_implementation = self.attn_implementation
        return cfg


@dataclass
class ExpertConfig:
    """One expert transformer that reads the backbone's KV cache (action expert or world model).

    Layer ``l`` attends to backbone layer ``layer_stride * l`` (2l for the action expert, 7l for the
    world model), through learned ``head_dim x head_dim`` projections of its keys and values.
    """

    num_layers: int = 14
    hidden_size: int = 1024
    intermediate_size: int = 2816
    num_heads: int = 8
    head_dim: int = 128
    layer_stride: int = 2
    rms_norm_eps: float = 1e-6

    def backbone_layers(self) -> list[int]:
        return [self.layer_stride * i for i in range(self.num_layers)]


@dataclass
class WorldModelConfig:
    """Training-only world-model expert and its DINOv3 teacher (paper appendix C)."""

    enabled: bool = True
    expert: ExpertConfig = field(
        default_factory=lambda: ExpertConfig(
            num_layers=4, hidden_size=1024, intermediate_size=4096, num_heads=8, head_dim=128, layer_stride=7
        )
    )
    motion_dim: int = 16  # flattened 4x4 relative camera motion
    teacher_image_size: int = 384
    teacher_patch_size: int = 16
    teacher_hidden_size: int = 1024  # C_DINO
    # transformers DINOv3ViTConfig fields for a randomly initialised teacher (tests); None = ViT-L/16
    teacher_config: dict[str, Any] | None = None
    loss_weight: float = 1.0
    # "paper": eq. (wm_loss), squared L2 over channels, mean over positions; "mean": mean over all
    loss_reduction: str = "paper"

    @property
    def grid(self) -> int:
        """Side of the DINOv3 patch grid (24 for ViT-L/16 at 384)."""
        return self.teacher_image_size // self.teacher_patch_size

    @property
    def num_queries(self) -> int:
        """L_z = (H_v / 2) * (W_v / 2): the 2x2-merged grid (144 for the paper)."""
        return (self.grid // 2) ** 2


@dataclass
class FlowConfig:
    """Flow matching with training-time real-time chunking (RTC)."""

    beta_alpha: float = 1.5
    beta_beta: float = 1.0
    time_s: float = 0.999  # eta ~ Beta((s - eta) / s; 1.5, 1): never exactly clean
    num_noise_samples: int = 4  # eta draws per sample, sharing one backbone pass
    train_max_delay: int = 0  # d ~ U{0..train_max_delay}; 0 in pre-training, 5 in post-training
    num_inference_steps: int = 10
    #: scale of the initial noise eps at inference (1 = the training distribution). Below 1 trades
    #: the chunk's diversity for smoothness: 0 integrates from eps = 0, a deterministic chunk near
    #: the conditional mean (measured: roughness 3.5 -> 0.08 mm per step on an undertrained model).
    inference_noise_scale: float = 1.0

    def noise_scale(self, value: float | None = None) -> float:
        """``value`` (default: ``inference_noise_scale``), checked to lie in [0, 1]."""
        scale = self.inference_noise_scale if value is None else float(value)
        if not 0.0 <= scale <= 1.0:
            raise ValueError(f"noise_scale must be in [0, 1], got {scale}")
        return scale
    time_embed_scale: float = 1000.0  # eta in [0, 1] scaled before the sinusoidal embedding
    #: weight of the 6 wrist-position dimensions in L_CFM against 1 for the other 42 (1: the paper's
    #: plain mean). Why: the reach lives in 3 of 48 dimensions, so an equal mean lets a chunk that
    #: moves the right amount in the average direction cost little (session 15: 5-12 cm chunk-end
    #: errors on held-out demonstrations at the paper's weighting)
    wrist_pos_weight: float = 1.0
    deploy_delay: int = 4
    deploy_keep_steps: int = 12  # of 32 predicted steps, keep 12: 4 prefix + 8 executed
    #: probability that a training sample's committed prefix is slowed down: moved toward holding
    #: still (the relative "stay" action) by a factor alpha ~ U(0, 1), the suffix target unchanged.
    #: Why: the prefix is the chunk's only sign of the current velocity, and in closed loop it is the
    #: policy's own earlier plan; a plan that moves too little then makes the next one move too little,
    #: down to a standstill above the object (session 19: `press_button` 3/20 with the prefix, 9/20
    #: without it). Seen slowed, the model learns to leave a sluggish prefix for the demonstrated motion.
    slow_prefix_p: float = 0.0
    #: probability that a training sample's committed prefix drifts: both wrists' positions move off the
    #: demonstration along a ramp that reaches a random offset ~ N(0, prefix_drift_m^2) per axis at the
    #: last prefix step, the suffix target unchanged (needs ``act_point.reach_fraction``, whose
    #: ``action_pos_scale`` converts metres). Why: conditioned on its own earlier plan the button hand
    #: rises 0.3-1.2 cm over each chunk's first new steps and only then plans the press, which it never
    #: executes (session 20: unconditioned chunks of the same observations go straight down); seen
    #: drifting the wrong way, the model learns to return to the demonstrated path instead of going on.
    prefix_drift_p: float = 0.0
    prefix_drift_m: float = 0.01


#: where on a hand the reach starts: the wrist (the action's own origin) or the centroid of the five
#: fingertips (where a grasp or a press happens; the wrist stops 15-18 cm short of a grasped object)
REACH_SITES = ("wrist", "fingertips")


@dataclass
class ActPointConfig:
    """The policy's own pointer: where the instructed hand should act, given to the action expert.

    On every policy pass the backbone's pointer head (``backbone.point_head_dim``) scores the head
    camera's current-frame tokens against the prompt's last token; the chosen point (a soft-argmax
    in the 3x3 cells around the best one, normalised image coordinates) is embedded and added to the
    action expert's AdaLN conditioning. Training adds the pointer's cross-entropy against the token
    that holds the demonstration's act point (the recorder's ``act_point.npy``, projected into the
    frame) and, with probability ``teacher_p``, conditions on that labelled point instead of the
    head's own choice. Why: in simulation the tiny policy's hand ends 15-17 cm from the named object
    (a scripted grasp gets to 5.5 cm) although the pointer head finds the object 74-91 % of the time;
    the expert reads the backbone's KV, not the pointer's answer. Off by default: released and older
    checkpoints load unchanged.
    """

    enabled: bool = False
    loss_weight: float = 0.2
    teacher_p: float = 0.5
    fourier_bands: int = 6
    #: also give the expert the point in each wrist's frame (:mod:`services.policy.model.reach`): the
    #: pointer's cell, back-projected with a depth the policy predicts for it. Why: the image-space
    #: point alone was ignored (session 15: a 12 cm shift of it moved the chunk by 0.02 cm).
    reach: bool = False
    #: weight of the depth head's L1 loss on log depth at the labelled cell
    depth_loss_weight: float = 1.0
    #: length unit of the reach features (m)
    reach_scale_m: float = 0.25
    #: with ``reach``: the expert also outputs, per action step and hand, three gains that move the
    #: wrist along the direction to the point (the velocity's wrist-position dims get ``gain * u``,
    #: u the unit reach vector in that wrist's frame). Why: the embedding alone learns slowly; this
    #: way the direction comes from the geometry and the network only says how far, and which hand.
    reach_direction: bool = False
    #: with ``reach``: per action step and hand, one fraction of the whole reach vector is added to the
    #: velocity's wrist positions (``lam * r``, r in metres converted to normalised action units by the
    #: transform's ``action_pos_scale``), so lam = 1 puts the wrist on the point whatever its distance.
    #: Why: a gain on the unit direction has to learn the distance as well; after 1000 steps the chunk
    #: followed a 12 cm shift of the point by 2-3 cm (session 16). A fraction of the vector is scale-free.
    reach_fraction: bool = False
    #: where the reach starts on each hand (:data:`REACH_SITES`): the wrist,
    #: or the centroid of the fingertips, so that ``reach_fraction`` lam = 1 puts the fingers, not the
    #: wrist, on the point. Why: at a scripted grasp the wrist is 15-18 cm from the object's centre, an
    #: offset the network would otherwise have to learn to scale with lam.
    reach_site: str = "wrist"
    #: a sub-cell offset head: the point is the best cell's centre plus an offset (in cell units)
    #: regressed from that cell's token, trained with L1 against the label. Why: a cell of the
    #: merged-token grid is 16 px, about 15 cm on the table at 128x96, and the soft-argmax over the
    #: 3x3 neighbourhood left the labelled point 7 px off offline (session 24), where a grasp needs ~2 cm.
    offset: bool = False
    offset_loss_weight: float = 1.0
    #: with ``offset`` and ``reach``: the depth head also gives, per cell, the slope of log depth
    #: across the cell, so the depth is read at the refined point, not at the cell's centre. Why: a
    #: 16-px cell spans ~10 cm of depth on the table as the head camera looks down on it, about the
    #: depth head's whole offline error (L1 0.028 on log depth, ~2.4 cm at 0.8 m), and the hand closed
    #: 3-4 cm above the ball where the depth was 3 cm short (session 24's probe).
    depth_slope: bool = False
    #: with ``reach``: a reach prior (:mod:`services.policy.model.reach_prior`), an MLP from the reach
    #: features and a bag of the instruction's token embeddings (no image, no state) to the whole
    #: chunk, trained by masked L2; the flow expert then models the rest, ``a - prior``. Why: with the
    #: exact point such an MLP picks 13 of 20 new scenes where one given the state history picks 0 and
    #: the expert 2-4 of 8 (session 37): the state lets a cloned policy copy its demonstrations.
    reach_prior: bool = False
    reach_prior_hidden: int = 512
    reach_prior_layers: int = 3
    reach_prior_dropout: float = 0.1
    reach_prior_loss_weight: float = 1.0
    #: at inference the chunk is ``prior + reach_prior_flow_scale * residual``; 0 serves the prior alone
    #: (the flow is then not run). Why: with the exact point the prior alone pressed the button in 7 of
    #: 8 scenes and prior + flow in 2 (session 38): the residual undid what the prior got right.
    reach_prior_flow_scale: float = 1.0
    #: with ``reach``: a point locator (:mod:`services.policy.model.locator`), a small convolutional
    #: network on the head camera's current frame at full input resolution, FiLM-conditioned on the
    #: instruction's bag of token embeddings, gives the point (4-px cells plus a sub-cell offset) and
    #: its depth in place of the backbone's pointer and depth head. Why: the pointer's 16-px tokens
    #: miss the small objects on new layouts by 10-18 px, and the reach prior presses the neighbouring
    #: button on that error; with the true pixel it presses 10 of 20 instead of 1 (session 38).
    locator: bool = False
    locator_channels: tuple[int, ...] = (32, 48, 64, 64)
    locator_loss_weight: float = 1.0
    #: served with a locator: the point follows the previous chunk's (a Gaussian of this many pixels
    #: on the cell scores, ``PointLocator.point``); 0 chooses afresh on every frame
    locator_track_px: float = 0.0
    #: with ``locator``: it also reads the head camera's metric depth image (sample key ``depth``,
    #: the transform's ``head_depth``) as two more input channels. Why: from colour alone its depth at
    #: the true pixel is 1-1.8 cm off on new layouts, and the true 3-D point moved 2 cm toward the
    #: camera picks 4 of 20 where the point itself picks 10 (session 43)
    locator_depth: bool = False


@dataclass
class EgoSteerConfig:
    name: str = "egosteer-2b"
    inputs: InputConfig = field(default_factory=InputConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    action_expert: ExpertConfig = field(default_factory=ExpertConfig)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    vlm_loss_weight: float = 0.05
    act_point: ActPointConfig = field(default_factory=ActPointConfig)

    def validate(self) -> "EgoSteerConfig":
        """Fail early on sizes that cannot fit together (the joint attention pairs heads with KV heads)."""
        b = self.backbone
        for label, ex in (("action_expert", self.action_expert), ("world_model", self.world_model.expert)):
            if ex.head_dim != b.head_dim:
                raise ValueError(f"{label}.head_dim {ex.head_dim} != backbone head_dim {b.head_dim}")
            if ex.num_heads % b.num_key_value_heads:
                raise ValueError(f"{label}.num_heads {ex.num_heads} not a multiple of backbone KV heads")
            if ex.num_heads * ex.head_dim != ex.hidden_size:
                raise ValueError(f"{label}: num_heads * head_dim must equal hidden_size")
            last = ex.backbone_layers()[-1]
            if last >= b.num_hidden_layers:
                raise ValueError(f"{label} reads backbone layer {last} but it has {b.num_hidden_layers}")
            if ex.head_dim // 2 != sum(b.mrope_section):
                raise ValueError("mrope_section must sum to head_dim / 2")
        i = self.inputs
        unit = b.patch_size * b.spatial_merge_size
        if i.image_height % unit or i.image_width % unit:
            raise ValueError(f"image size must be a multiple of patch*merge = {unit}")
        if i.drop_camera is not None and i.drop_camera not in i.cameras:
            raise ValueError(f"drop_camera {i.drop_camera!r} is not one of {i.cameras}")
        if self.flow.wrist_pos_weight <= 0:
            raise ValueError("flow.wrist_pos_weight must be > 0")
        if i.state_jitter_m < 0 or not 0.0 <= i.state_jitter_p <= 1.0:
            raise ValueError("inputs.state_jitter_m must be >= 0 and state_jitter_p in [0, 1]")
        if not 0.0 <= self.flow.slow_prefix_p <= 1.0:
            raise ValueError("flow.slow_prefix_p must be in [0, 1]")
        if not 0.0 <= self.flow.prefix_drift_p <= 1.0 or self.flow.prefix_drift_m < 0:
            raise ValueError("flow.prefix_drift_p must be in [0, 1] and flow.prefix_drift_m >= 0")
        if self.flow.prefix_drift_p > 0 and not self.act_point.reach_fraction:
            raise ValueError("flow.prefix_drift_p converts metres with action_pos_scale: set act_point.reach_fraction")
        if not 0 <= self.flow.train_max_delay < i.chunk_horizon:
            raise ValueError("train_max_delay must be in [0, chunk_horizon)")
        if self.world_model.grid % 2:
            raise ValueError("DINOv3 grid must be even (2x2 upsampling)")
        ap = self.act_point
        if ap.enabled:
            if b.point_head_dim <= 0:
                raise ValueError("act_point.enabled needs a pointer head: set backbone.point_head_dim > 0")
            if "head" not in i.cameras:
                raise ValueError("act_point.enabled points in the head camera, which is not in inputs.cameras")
            if not 0.0 <= ap.teacher_p <= 1.0:
                raise ValueError("act_point.teacher_p must be in [0, 1]")
        if ap.reach and not ap.enabled:
            raise ValueError("act_point.reach back-projects the act point: set act_point.enabled")
        if ap.reach_direction and not ap.reach:
            raise ValueError("act_point.reach_direction moves along the reach: set act_point.reach")
        if ap.reach_fraction and not ap.reach:
            raise ValueError("act_point.reach_fraction moves along the reach: set act_point.reach")
        if ap.reach_prior and not ap.reach:
            raise ValueError("act_point.reach_prior maps the reach to a chunk: set act_point.reach")
        if ap.reach_prior_hidden < 1 or ap.reach_prior_layers < 1 or not 0.0 <= ap.reach_prior_dropout < 1.0:
            raise ValueError("act_point.reach_prior_hidden and _layers must be >= 1 and _dropout in [0, 1)")
        if ap.reach_prior_loss_weight < 0 or not 0.0 <= ap.reach_prior_flow_scale <= 1.0:
            raise ValueError("act_point.reach_prior_loss_weight must be >= 0 and reach_prior_flow_scale in [0, 1]")
        if ap.locator and not ap.reach:
            raise ValueError("act_point.locator gives the reach its point and depth: set act_point.reach")
        if ap.locator and (len(ap.locator_channels) < 3 or any(c < 8 or c % 8 for c in ap.locator_channels)):
            raise ValueError("act_point.locator_channels: at least 3 blocks, each a positive multiple of 8")
        if ap.locator_depth and not ap.locator:
            raise ValueError("act_point.locator_depth is the locator's depth input: set act_point.locator")
        if ap.locator_track_px < 0:
            raise ValueError("act_point.locator_track_px must be >= 0 (0: no track)")
        if ap.locator and (i.image_height % 4 or i.image_width % 4 or ap.locator_loss_weight < 0):
            raise ValueError("act_point.locator needs an image size divisible by 4 and locator_loss_weight >= 0")
        if ap.reach_site not in REACH_SITES:
            raise ValueError(f"act_point.reach_site must be one of {REACH_SITES}, got {ap.reach_site!r}")
        if ap.offset and not ap.enabled:
            raise ValueError("act_point.offset refines the pointer's cell: set act_point.enabled")
        if ap.depth_slope and not (ap.offset and ap.reach):
            raise ValueError("act_point.depth_slope reads the depth at the offset point: set act_point.offset and reach")
        if ap.offset_loss_weight < 0:
            raise ValueError("act_point.offset_loss_weight must be >= 0")
        if ap.reach_scale_m <= 0 or ap.depth_loss_weight < 0:
            raise ValueError("act_point.reach_scale_m must be > 0 and depth_loss_weight >= 0")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EgoSteerConfig":
        """Inverse of :meth:`to_dict`; unknown keys are an error (a config from another version)."""
        return _from_dict(cls, d).validate()


def _from_dict(tp: type, d: dict[str, Any]) -> Any:
    names = {f.name: f for f in dataclasses.fields(tp)}
    unknown = set(d) - set(names)
    if unknown:
        raise ValueError(f"unknown {tp.__name__} fields: {sorted(unknown)}")
    kwargs = {}
    hints = {
        "inputs": InputConfig,
        "backbone": BackboneConfig,
        "action_expert": ExpertConfig,
        "world_model": WorldModelConfig,
        "flow": FlowConfig,
        "expert": ExpertConfig,
        "act_point": ActPointConfig,
    }
    for k, v in d.items():
        if k in hints and isinstance(v, dict):
            v = _from_dict(hints[k], v)
        elif isinstance(v, list):
            v = tuple(v)
        kwargs[k] = v
    return tp(**kwargs)


def _egosteer_2b() -> EgoSteerConfig:
    return EgoSteerConfig(name="egosteer-2b")


def _egosteer_tiny() -> EgoSteerConfig:
    """Same structure, CPU sized: 4 backbone layers, 2-layer experts, 64x64 images, 4-frame history."""
    from services.policy.model.tokenizer import TINY_VOCAB_SIZE, special_token_ids_tiny

    ids = special_token_ids_tiny()
    return EgoSteerConfig(
        name="egosteer-tiny",
        inputs=InputConfig(
            image_height=64,
            image_width=64,
            history_frames=4,
            max_instruction_tokens=96,  # the longest simulator instruction is 73 tokens
        ),
        backbone=BackboneConfig(
            vocab_size=TINY_VOCAB_SIZE,
            hidden_size=128,
            intermediate_size=256,
            num_hidden_layers=4,
            num_attention_heads=4,
            num_key_value_heads=2,
            head_dim=32,
            rope_theta=10000.0,
            mrope_section=(6, 5, 5),
            max_position_embeddings=4096,
            vision_depth=2,
            vision_hidden_size=64,
            vision_intermediate_size=128,
            vision_num_heads=2,
            patch_size=8,
            num_position_embeddings=64,
            deepstack_visual_indexes=(0,),
            pad_token_id=ids[PAD_TOKEN],
            image_token_id=ids[IMAGE_TOKEN],
            video_token_id=ids[VIDEO_TOKEN],
            vision_start_token_id=ids[VISION_START_TOKEN],
            vision_end_token_id=ids[VISION_END_TOKEN],
            proprio_token_id=ids[PROPRIO_TOKEN],
        ),
        action_expert=ExpertConfig(
            num_layers=2, hidden_size=64, intermediate_size=128, num_heads=2, head_dim=32, layer_stride=2
        ),
        world_model=WorldModelConfig(
            expert=ExpertConfig(
                num_layers=2, hidden_size=64, intermediate_size=128, num_heads=2, head_dim=32, layer_stride=3
            ),
            teacher_image_size=64,
            teacher_patch_size=8,
            teacher_hidden_size=32,
            teacher_config=dict(
                hidden_size=32,
                intermediate_size=64,
                num_hidden_layers=1,
                num_attention_heads=2,
                patch_size=8,
                image_size=64,
                num_register_tokens=4,
            ),
        ),
        flow=FlowConfig(num_inference_steps=10),
    )


CONFIGS = {
    "egosteer-2b": _egosteer_2b,
    "egosteer-tiny": _egosteer_tiny,
}


def get_config(name: str, **overrides: Any) -> EgoSteerConfig:
    """A fresh copy of a named configuration; ``overrides`` replace top-level sections or fields."""
    if name not in CONFIGS:
        raise KeyError(f"unknown config {name!r}; known: {sorted(CONFIGS)}")
    cfg = CONFIGS[name]()
    for k, v in overrides.items():
        if not hasattr(cfg, k):
            raise KeyError(f"EgoSteerConfig has no field {k!r}")
        setattr(cfg, k, copy.deepcopy(v))
    return cfg.validate()


def list_configs() -> list[str]:
    return sorted(CONFIGS)
