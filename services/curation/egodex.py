"""EgoDex (Apple, hdf5) support: native annotations into the episode format, and ground truth.

EgoDex comes with camera poses and ARKit hand joints from the headset, so its importer skips the
pre-filter's detector and the whole 4D motion stage: the native joints map onto MediaPipe's 21-point
order and go through the same state construction as reconstructed hands.

File layout (see the data MANIFEST): ``camera/intrinsic`` (3x3 for 1920x1080),
``transforms/camera`` (T, 4, 4) camera-to-world in OpenCV axes, ``transforms/<joint>`` world
poses, ``confidences/<joint>``; the file's attributes carry LLM descriptions of the task.
"""

from __future__ import annotations

import numpy as np

from shared.geometry import invert_transform

#: ARKit joint names in MediaPipe's 21-landmark order (wrist, thumb CMC..tip, index MCP..tip, ...).
_FINGERS = ("IndexFinger", "MiddleFinger", "RingFinger", "LittleFinger")
ARKIT_21 = (
    ["Hand", "ThumbKnuckle", "ThumbIntermediateBase", "ThumbIntermediateTip", "ThumbTip"]
    + [f"{f}{p}" for f in _FINGERS for p in ("Knuckle", "IntermediateBase", "IntermediateTip", "Tip")]
)


def load_egodex(path: str) -> dict:
    """Native annotations: K, T_w_c (T,4,4), keypoints (T, 2, 21, 3) world, confidences (T, 2), attrs."""
    import h5py

    with h5py.File(path, "r") as f:
        K = np.asarray(f["camera/intrinsic"][:], np.float64)
        T_w_c = np.asarray(f["transforms/camera"][:], np.float64)
        kp = np.zeros((len(T_w_c), 2, 21, 3))
        conf = np.zeros((len(T_w_c), 2))
        for j, side in enumerate(("left", "right")):
            for k, name in enumerate(ARKIT_21):
                kp[:, j, k] = f[f"transforms/{side}{name}"][:, :3, 3]
            conf[:, j] = f[f"confidences/{side}Hand"][:]
        attrs = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in f.attrs.items()}
    attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in attrs.items()}
    # the headset's pose matrices carry float32 noise; re-orthonormalise rotations
    U, _, Vt = np.linalg.svd(T_w_c[:, :3, :3])
    T_w_c[:, :3, :3] = U @ Vt
    T_w_c[:, 3] = [0, 0, 0, 1]
    return {"K": K, "T_w_c": T_w_c, "T_c_w": invert_transform(T_w_c), "kp_world": kp, "confidence": conf,
            "attrs": attrs, "native_size": (1920, 1080)}


def egodex_instructions(attrs: dict) -> list[str]:
    """The dataset's own LLM descriptions, in order (used when no labelling endpoint is set)."""
    out = []
    for key in ("llm_description", "llm_description2"):
        v = attrs.get(key)
        if isinstance(v, str) and v.strip():
            out.append(v.strip())
    if not out and isinstance(attrs.get("task"), str):
        out.append(attrs["task"])
    return out
