"""The EgoSteer model: Qwen3-VL backbone, DiT action expert, training-only world model, flow matching.

Public API used by the trainer (issue 6) and the policy server::

    from services.policy.model import (
        get_config, build_model, EgoSteerPolicy,          # configs and the model
        EgoSteerTransform, NormStats, default_transform,  # the shared input pipeline
        DinoTeacher,                                      # world-model targets
        save_checkpoint, load_checkpoint,                 # checkpoint directories
    )
"""

from services.policy.model.checkpoint import CheckpointError, LoadedCheckpoint, load_checkpoint, save_checkpoint
from services.policy.model.config import EgoSteerConfig, get_config, list_configs
from services.policy.model.policy import EgoSteerPolicy, LossOutput, SampleOutput, build_model
from services.policy.model.preprocess import (
    EgoSteerTransform,
    InputError,
    InstructionTooLong,
    NormStats,
    compute_norm_stats,
    default_transform,
    history_indices,
    relative_camera_motion,
)
from services.policy.model.world_model import DinoTeacher

__all__ = [
    "CheckpointError",
    "DinoTeacher",
    "EgoSteerConfig",
    "EgoSteerPolicy",
    "EgoSteerTransform",
    "InputError",
    "InstructionTooLong",
    "LoadedCheckpoint",
    "LossOutput",
    "NormStats",
    "SampleOutput",
    "build_model",
    "compute_norm_stats",
    "default_transform",
    "get_config",
    "history_indices",
    "list_configs",
    "load_checkpoint",
    "relative_camera_motion",
    "save_checkpoint",
]
