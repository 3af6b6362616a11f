"""Spatial-grounding conversations from simulated scenes: the paper's pointing co-training, offline.

The paper co-trains EgoSteer on pointing and referring data (RoboPoint, RefSpatial; appendix C.1) so the
backbone keeps a pretrained VLM's grounding: which pixel an instruction is about. The tiny backbone here
starts from random weights and has no such data offline, so this module makes it from the simulator:
seeded scenes, rendered from the robot's own cameras, each with the task's instruction and the image
point of what it names (the target, the handle, the button, the receptacle), on Qwen3-VL's [0, 1000]
scale. The records are in ``services/trainer/vlm.py``'s format and plug into ``vlm.path`` unchanged.

Seeds are the caller's: keep them apart from the evaluation seeds (10000-...) and from the demonstration
seeds (0-...) so that no evaluated scene is ever seen with its answer.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from shared.geometry import project_pinhole
from shared.points import format_point

#: Where to point for the object the instruction is about, per task goal key (else the target's centre).
CONTACT_KEYS: tuple[str, ...] = ("handle_pos", "press_point", "lid_edge")
#: Occluded when the rendered depth at the point is this much nearer than the point itself (metres).
OCCLUSION_MARGIN = 0.03


def contact_point(goal: dict[str, Any]) -> Any:
    """The goal's point of contact (handle, press point, lid edge), or None: the object's centre is it."""
    return next((goal[k] for k in CONTACT_KEYS if k in goal), None)


def act_point(task: Any, world: Any) -> np.ndarray | None:
    """World point where the named hand should act now: the goal's contact point (handle, button, lid edge)
    or the target's centre; None for tasks without a single target. Once the target is in the hands and
    on its way, it is where the target should go (:func:`destination`): the hand holds it by then, and
    the reach toward the destination is what tells the rest of the motion (how far to carry, pull or
    lift) from its start. The first question of :func:`scene_questions` is this point on a reset scene,
    read from the live task so a recorder can log it every frame.
    """
    goal = task.goal(world) or {}
    target = task.roles().get("target")
    dest = destination(task, world, goal, target) if isinstance(target, str) else None
    if dest is not None:
        return dest
    contact = contact_point(goal)
    if contact is not None:
        return np.asarray(contact, dtype=np.float64)
    return np.asarray(world.pos(target), dtype=np.float64) if isinstance(target, str) else None


#: lifted this far (metres) above its start and held, a placing task's target is being carried
CARRY_LIFT = 0.03
#: a container's drop point: the target's bottom this far above the rim (the scripted operator's release)
DROP_CLEARANCE = 0.015
#: lifted this far (metres) with both hands on it, a box is being lifted
LIFT_STARTED = 0.005
#: a drawer's pull ends this far (metres) past the opening its task needs
PULL_MARGIN = 0.03
#: a lift with both hands ends this far (metres) above the height its task needs
LIFT_MARGIN = 0.03


def destination(task: Any, world: Any, goal: dict[str, Any], target: str) -> np.ndarray | None:
    """Where the held target should go, once it is held and on its way; None before (and for tasks
    whose target goes nowhere: a button, a lid closed about its hinge).

    - a placing task's carried target (:func:`carried`): its :func:`drop_point`;
    - a drawer with a hand on it: where its handle is at the needed opening plus :data:`PULL_MARGIN`
      (from the touch on, not once it moves: the press on the bar that starts the pull moves nothing,
      and a policy that reads the handle there cannot tell pressing from pulling);
    - a box lifted :data:`LIFT_STARTED` with both hands on it: its start raised to the needed height plus
      :data:`LIFT_MARGIN`.
    Each is a fixed world point, so the reach toward it shrinks as the motion goes on.
    """
    if {"pull_dir", "handle_pos", "opening", "open_at_least"} <= set(goal):
        if not world.hands_touching(target):
            return None
        pull = np.asarray(goal["pull_dir"], dtype=np.float64)
        left = float(goal["open_at_least"]) + PULL_MARGIN - float(goal["opening"])
        return np.asarray(goal["handle_pos"], dtype=np.float64) + pull / np.linalg.norm(pull) * left
    if "held_height" in goal and "start_pos" in goal and getattr(task, "hand", None) == "both":
        start = np.asarray(goal["start_pos"], dtype=np.float64)
        if float(world.pos(target)[2] - start[2]) <= LIFT_STARTED or world.hands_touching(target) != {"left", "right"}:
            return None
        return start + [0.0, 0.0, float(goal["held_height"]) + LIFT_MARGIN]
    drop = drop_point(task, goal, target)
    if drop is not None and carried(task, world, target):
        return drop
    return None


def carried(task: Any, world: Any, target: str) -> bool:
    """Whether the target is held by a hand and lifted :data:`CARRY_LIFT` above where it started."""
    start = getattr(task, "initial", {}).get(target)
    return (start is not None and float(world.pos(target)[2] - start[2]) > CARRY_LIFT
            and bool(world.hands_touching(target)))


def drop_point(task: Any, goal: dict[str, Any], target: str) -> np.ndarray | None:
    """Where a placing task's target should go, or None (not a placing task): over a container's opening
    with its bottom :data:`DROP_CLEARANCE` above the rim (``rim_z``), else the goal's centre (a plate's,
    a stacking base's top)."""
    if "center" not in goal or not ({"receptacle", "base"} & set(task.roles())):
        return None
    c = np.asarray(goal["center"], dtype=np.float64).copy()
    if "rim_z" in goal:
        from services.simulator.scene import half_height

        info = getattr(task, "objects", {}).get(target)
        c[2] = float(goal["rim_z"]) + (half_height(info.size) if info is not None and info.size else 0.0) + DROP_CLEARANCE
    return c


def project(p_world: Sequence[float], K: np.ndarray, T_c_w: np.ndarray, width: int, height: int,
            depth: np.ndarray | None = None, extent: float = 0.0) -> tuple[int, int] | None:
    """Pixel of a world point on the [0, 1000] scale, or None if behind the camera, off the image or occluded.

    OpenCV pinhole with the principal point at the image centre, pixel centres at integers
    (``services/simulator/cameras.py``), so pixel u covers [u - 0.5, u + 0.5) and maps to (u + 0.5) / W.
    ``extent``: how far the visible surface may lie in front of the point (an object's centre is inside it).
    """
    uvz = project_pinhole(p_world, K, T_c_w)
    if uvz is None:
        return None
    u, v, z = uvz
    if not (-0.5 <= u < width - 0.5 and -0.5 <= v < height - 0.5):
        return None
    if depth is not None:
        d = float(depth[int(round(v)), int(round(u))])
        if 0.0 < d < z - OCCLUSION_MARGIN - extent:
            return None
    return int(round((u + 0.5) / width * 1000)), int(round((v + 0.5) / height * 1000))


def _phrase(obj: dict[str, Any], name: str) -> str:
    colour, noun = obj.get("color"), obj.get("noun")
    return f"{colour} {noun}" if colour and noun else name.replace("_", " ")


def scene_questions(priv: dict[str, Any], instruction: str, rng: np.random.Generator, others: int = 1
                    ) -> list[tuple[str, str, Sequence[float], float]]:
    """(question, label, world point, extent) for one scene: the instruction's object, its receptacle, other objects.

    The first question is the instruction itself, so the backbone learns to ground the very text the
    policy is prompted with; the last ones name ``others`` random other objects (0: every one, in a random
    order) by colour and noun, so look-alikes (same noun, other colour) are told apart by name too. Naming
    them all gives one image as many binding examples as it has objects, for one pass of its tokens.
    """
    roles, goal, objects = priv.get("roles", {}), priv.get("goal", {}) or {}, priv.get("objects", {})
    out: list[tuple[str, str, Sequence[float], float]] = []

    def extent(name: str | None) -> float:
        return float(max(objects[name].get("size") or [0.0])) if name in objects else 0.0

    target = roles.get("target")
    first = f"instruction: {instruction}\nPoint to where the hand should act."
    contact = contact_point(goal)
    if contact is not None:
        out.append((first, str(target), contact, 0.0))
    elif target in objects:
        out.append((first, str(target), objects[target]["pos"], extent(target)))
    rec = roles.get("receptacle")
    if rec in objects:
        out.append(("Point to where the object should go.", str(rec), objects[rec]["pos"], extent(rec)))
    names = [n for n in objects if n != target and n != rec and objects[n].get("color") and objects[n].get("noun")]
    if others < 0:
        raise ValueError("others must be >= 0 (0: every other object)")
    if names:
        if others == 1:  # one draw, as the first exports did (their records stay reproducible)
            picked = [names[int(rng.integers(len(names)))]]
        else:
            order = [names[i] for i in rng.permutation(len(names))]
            picked = order if others == 0 else order[:others]
        for n in picked:
            out.append((f"Point to the {_phrase(objects[n], n)}.", n, objects[n]["pos"], extent(n)))
    return out


def scene_records(sim: Any, task: str, seed: int, cameras: Sequence[str], image_dir: Path, root: Path,
                  others: int = 1) -> list[dict[str, Any]]:
    """Reset one seeded scene, render it, and return one record per camera that sees the first point."""
    import cv2

    sim.reset(task, seed)
    priv = sim.privileged()
    rng = np.random.default_rng(seed)
    questions = scene_questions(priv, sim.instruction, rng, others)
    frames = sim.render(list(cameras))
    records = []
    for cam in cameras:
        fr = frames[cam]
        h, w = fr.rgb.shape[:2]
        turns = []
        for i, (q, label, p, ext) in enumerate(questions):
            xy = project(p, fr.K, fr.T_c_w, w, h, fr.depth, ext)
            if xy is None:
                if i == 0:
                    break  # the instruction's own object is not visible from this camera: no record
                continue
            turns.append({"user": q, "assistant": format_point(*xy)})
        if not turns:
            continue
        hand = priv.get("hand")
        if hand:
            turns.append({"user": "Which hand should do it?", "assistant": {"both": "Both hands.", "either": "Either hand."}
                          .get(hand, f"The {hand} hand.")})
        name = image_dir / f"{task}_{seed}_{cam}.png"
        cv2.imwrite(str(name), cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR))
        records.append({"images": [str(name.relative_to(root))], "texts": turns,
                        "meta": {"task": task, "seed": seed, "camera": cam}})
    return records


def write_grounding(out: Path | str, tasks: Sequence[str], scenes: int, seed0: int,
                    image_size: tuple[int, int] = (128, 96), cameras: Sequence[str] = ("head", "chest"),
                    progress: Callable[[int], None] | None = None,
                    forbidden_seeds: Iterable[range] = (), others: int = 1) -> dict[str, Any]:
    """Write ``scenes`` seeded scenes per task to ``out`` (``data.jsonl`` + ``images/``); returns counts.

    ``others``: how many other objects each record names by colour and noun (0: all of them).
    Refuses seeds inside ``forbidden_seeds`` (the evaluation's), so an evaluated scene never leaks.
    """
    from services.simulator.core import Simulator
    from services.simulator.tasks import TASKS

    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ValueError(f"unknown tasks {unknown}; see `egosteer sim tasks`")
    if scenes < 1:
        raise ValueError("scenes must be >= 1")
    seeds = range(seed0, seed0 + scenes)
    for r in forbidden_seeds:
        if seeds.start < r.stop and r.start < seeds.stop:
            raise ValueError(f"seeds {seeds.start}-{seeds.stop - 1} overlap the reserved seeds {r.start}-{r.stop - 1}")
    root = Path(out)
    image_dir = root / "images"
    image_dir.mkdir(parents=True, exist_ok=True)
    counts: dict[str, Any] = {"records": 0, "turns": 0, "per_task": {}}
    with Simulator(image_size=image_size, cameras=tuple(cameras), depth=True) as sim, \
            open(root / "data.jsonl", "w") as f:
        for seed in seeds:  # seed-major: any prefix of the file mixes the tasks
            for task in tasks:
                recs = scene_records(sim, task, seed, cameras, image_dir, root, others)
                for r in recs:
                    f.write(json.dumps(r) + "\n")
                counts["records"] += len(recs)
                counts["turns"] += sum(len(r["texts"]) for r in recs)
                counts["per_task"][task] = counts["per_task"].get(task, 0) + len(recs)
            if progress is not None:
                progress(1)
    (root / "manifest.json").write_text(json.dumps({"tasks": list(tasks), "seeds": [seeds.start, seeds.stop - 1],
                                                    "image_size": list(image_size), "cameras": list(cameras),
                                                    "others": others, **counts}, indent=1))
    return counts
