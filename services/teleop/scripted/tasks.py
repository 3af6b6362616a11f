"""Expert scripts for every simulator task: what a skilled operator does, step by step.

Each script is a generator over an :class:`~services.teleop.scripted.expert.Expert` (one ``yield``
per 10 ms tick). Scripts read the privileged world when they need it and react to what happened
(a grasp that slipped is retried, a placement is computed from where the object sits in the hand),
so they also work when started from the middle of a task (an operator taking over from a policy).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from services.simulator import robot_mjcf as rm
from services.simulator.kinematics import grasp_heading, top_grasp_flange_pose, wrist_rotation, yaw_of
from services.simulator.scene import half_height as scene_half_height
from services.teleop.scripted.expert import CLOSED, OPEN, PINCH, POINT, PREGRASP, WRAP, Expert, Script, other
from shared.geometry import axis_angle_to_matrix, make_transform, quat_to_matrix

TABLE_Z = rm.TABLE_HEIGHT


# ============================================================================ shared skills
PARKED_TOL_M = 0.03  #: an idle hand this near its parking place is left where it is


def park(ex: Expert, side: str, dx: float = -0.08, dy: float = 0.12, dz: float = 0.02,
         relative: bool = False) -> Script:
    """Move an idle hand out of the way (back and outward), so the working arm can cross over.

    The place is the episode's start pose plus the offset, so parking is idempotent: a script
    started again after a takeover (:meth:`Expert.replan`) leaves an already parked hand there
    instead of moving it another step outward while the working hand waits; after a takeover a hand
    the policy left elsewhere is parked beside the script (:meth:`Expert.alongside`). Sequential
    parking put 0.6-3.4 s of a still working hand at the head of every one-handed DAgger segment
    (median 1.25 s of 3-9 s), a mid-task stall for the refinement to learn. ``relative``: from
    where the hand is now (a hand parked after it has worked)."""
    s = 1.0 if side == "left" else -1.0
    goal = (ex.wrist[side] if relative else ex.home[side]).copy()
    goal[:3, 3] += np.array([dx, s * dy, dz])
    if relative:
        yield from ex.move(side, goal, scale=0.8)
    elif np.linalg.norm(ex.wrist[side][:3, 3] - goal[:3, 3]) < PARKED_TOL_M:
        return
    elif ex.taken_over:  # after a takeover: park it while the working hand gets going
        ex.alongside(ex.move(side, goal, scale=0.8))
    else:
        yield from ex.move(side, goal, scale=0.8)


def lifted(ex: Expert, side: str, name: str, z0: float, dz: float) -> bool:
    return side in ex.touching(name) and ex.pos(name)[2] > z0 + dz


def _hand_samples(ex: Expert, side: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (flange frame) and radii covering the hand's collision geoms in hand shape ``q``: the
    operator's sense of their own hand's size (the open thumb sticks out ~9 cm to the side)."""
    key = ("hand_samples", side, tuple(np.round(np.asarray(q, dtype=np.float64), 3)))
    hit = ex.notes.get(key)
    if hit is not None:
        return hit
    import mujoco

    m = ex.sim.model
    d = mujoco.MjData(m)
    d.qpos[:] = ex.sim.data.qpos
    for jn, v in rm.hand_joint_values(side, q).items():
        d.qpos[m.joint(jn).qposadr[0]] = v
    mujoco.mj_kinematics(m, d)
    hb = m.body(f"{side}_hand").id
    R_f, p_f = d.xmat[hb].reshape(3, 3), d.xpos[hb]
    k = 0 if side == "left" else 1
    pts, rad = [], []
    for g in np.flatnonzero(ex.sim.world.geom_hand == k):
        if not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        c, Rg, s = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
        t = int(m.geom_type[g])
        if t in (int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_CYLINDER)):
            for u in np.linspace(-1.0, 1.0, 3):
                pts.append(c + Rg[:, 2] * u * s[1])
                rad.append(s[0])
        elif t == int(mujoco.mjtGeom.mjGEOM_BOX):
            r = float(min(s))
            a, b = sorted(range(3), key=lambda i: -s[i])[:2]
            for u in np.linspace(-1.0, 1.0, 3):
                for v in np.linspace(-1.0, 1.0, 3):
                    pts.append(c + Rg[:, a] * u * max(s[a] - r, 0.0) + Rg[:, b] * v * max(s[b] - r, 0.0))
                    rad.append(r)
        else:
            pts.append(c)
            rad.append(float(s[0]))
    P = (np.asarray(pts) - p_f) @ R_f  # into the flange frame
    out = (P, np.asarray(rad))
    ex.notes[key] = out
    return out


def _geom_distance(m, d, g: int, P: np.ndarray) -> np.ndarray:
    """Signed distance (m) from world points ``P`` to geom ``g`` (box, cylinder, sphere, capsule)."""
    import mujoco

    c, R, s = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
    L = (P - c) @ R
    t = int(m.geom_type[g])
    if t == int(mujoco.mjtGeom.mjGEOM_BOX):
        q = np.abs(L) - s[:3]
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
    if t == int(mujoco.mjtGeom.mjGEOM_CYLINDER):
        q = np.stack([np.linalg.norm(L[:, :2], axis=1) - s[0], np.abs(L[:, 2]) - s[1]], axis=1)
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
    if t == int(mujoco.mjtGeom.mjGEOM_CAPSULE):
        z = np.clip(L[:, 2], -s[1], s[1])
        return np.linalg.norm(L - np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1), axis=1) - s[0]
    return np.linalg.norm(L, axis=1) - s[0]


def crowding(ex: Expert, side: str, name: str, G: np.ndarray, hand: np.ndarray = CLOSED, margin: float = 0.01) -> float:
    """How much a top grasp of ``name`` at wrist pose ``G`` would run the hand into its neighbours
    (sum of overlaps, m, with ``margin`` of room): the open hand at the grasp pose and half-closed
    toward ``hand``, checked against the neighbours' actual shapes. The open thumb sticks out ~9 cm
    to the side near the palm, the fingertips ~11 cm beyond the object's centre; a person grasps a
    can standing next to another one so that neither lands on it."""
    m, d = ex.sim.model, ex.sim.data
    objs = ex.refresh()["objects"]
    c = ex.pos(name)
    bid = m.body(name).id
    near = set()
    for other, o in objs.items():
        if other != name and float(np.linalg.norm(np.asarray(o["pos"])[:2] - c[:2])) < 0.3:
            near.add(m.body(other).id)
    if not near:
        return 0.0
    roots = m.body_rootid[m.geom_bodyid]
    geoms = [g for g in range(m.ngeom) if roots[g] in near and roots[g] != bid
             and (m.geom_contype[g] or m.geom_conaffinity[g])]
    F = ex.wrist_to_flange(G)
    pen = 0.0
    for q in (PREGRASP, 0.5 * (PREGRASP + np.asarray(hand))):
        P, r = _hand_samples(ex, side, q)
        W = P @ F[:3, :3].T + F[:3, 3]
        for g in geoms:
            pen += float(np.maximum(0.0, r + margin - _geom_distance(m, d, g, W)).sum())
    return pen


def free_heading(ex: Expert, side: str, name: str, hand: np.ndarray = CLOSED) -> float:
    """The grasp heading: the comfortable one, unless the hand would knock a neighbour there (then
    the smallest turn that clears it: quarter turns for boxes, any heading for round objects) and
    the arm can reach it."""
    size = ex.obj(name)["size"]
    from services.simulator.kinematics import fold_box_yaw

    c = ex.pos(name)[:2]
    if len(size) == 3:
        hq = grasp_heading(side, c, np.pi / 2, fold_box_yaw(yaw_of(ex.quat(name))))
        cands = [hq, hq + np.pi / 2, hq - np.pi / 2]
    else:
        h0 = grasp_heading(side, c) + float(ex.rng.normal(0.0, ex.style.heading_jitter))
        cands = [h0] + [h0 + s * a for a in (0.3, 0.6, 0.9, 1.2, 1.5) for s in (1.0, -1.0)]
    grasps = [ex.top_grasp(side, name, heading=h) for h in cands]
    crowd = [crowding(ex, side, name, G, hand) for G in grasps]
    least = min(crowd)
    if crowd[0] <= least + 0.002:
        return cands[0]  # (a steeper pitch is the answer to reach: reachable_grasp)
    for h, G, cr in zip(cands, grasps, crowd):
        if cr <= least + 0.002 and ex.reach_error(side, G) < 0.01:
            return h
    # nothing clear is reachable: the least crowded of the reachable ones
    ok = [(cr, h) for h, G, cr in zip(cands, grasps, crowd) if ex.reach_error(side, G) < 0.01]
    return min(ok)[1] if ok else cands[0]


def reachable_grasp(ex: Expert, side: str, name: str, *, pitch: float | None = None, heading: float | None = None,
                    depth: float = 0.0, hand: np.ndarray = CLOSED) -> np.ndarray:
    """The top grasp, steeper (fingers pointing more downward) if the arm cannot reach the default:
    low, far-out targets otherwise bring the forearm down onto the table. The heading avoids
    sweeping neighbouring objects (:func:`free_heading`)."""
    if heading is None:
        heading = free_heading(ex, side, name, hand)
    G = ex.top_grasp(side, name, pitch=pitch, heading=heading, depth=depth)
    if pitch is not None or ex.reach_error(side, G) < 0.004:
        return G
    cands = [G] + [ex.top_grasp(side, name, pitch=np.radians(p), heading=heading, depth=depth) for p in (35.0, 50.0)]
    return ex.most_reachable(side, cands)


def grasp(ex: Expert, side: str, name: str, *, lift: float = 0.1, attempts: int = 3, pitch: float | None = None,
          heading: float | None = None, depth: float = 0.0, hand: np.ndarray = CLOSED, feel: bool = False) -> Script:
    """Top grasp and lift; returns True when the object came up with the hand."""
    for _ in range(attempts):
        if ex.time_left() < 3.0:
            return False
        z0 = float(ex.pos(name)[2])
        G = reachable_grasp(ex, side, name, pitch=pitch, heading=heading, depth=depth, hand=hand)
        G[:3, 3] += ex.aim_error()
        pre = G.copy()
        pre[2, 3] += ex.uniform(*ex.style.approach_height)
        yield from ex.approach(side, pre, G, hand=PREGRASP)
        if feel:
            yield from ex.grip(side, hand)
        else:
            yield from ex.hand_to(side, hand)
        yield from ex.wait(0.1)
        up = G.copy()
        up[2, 3] += lift
        yield from ex.move(side, up, scale=0.6)
        yield from ex.wait(0.1)
        if lifted(ex, side, name, z0, 0.5 * lift):
            return True
        yield from ex.hand_to(side, PREGRASP, 0.3)
        yield from ex.move_by(side, (0.0, 0.0, 0.05))
    return False


def place(ex: Expert, side: str, name: str, p_goal: np.ndarray, *, above: float = 0.08, release: np.ndarray = PREGRASP,
          descend_scale: float = 0.4, retreat: float = 0.1, upright: bool = True, roll: bool = False,
          drop_tol: float | None = None, lean: bool = False) -> Script:
    """Carry the held object so its centre is at ``p_goal`` (turned upright), release, retreat up.

    ``roll`` (balls): loosen the grip, then lift away while the hand opens, so the fingers leave the
    ball from above instead of sweeping it.

    Returns False if the object slipped out on the way (the caller re-grasps). Release order
    matters on this hand: fingers first, then the thumb. The fingers press the object toward the
    opposed thumb; taking the thumb away first lets them shove it (measured: 5-10 cm). The wrist is
    turned so the object, tilted in the grasp by the hand's pitch, lands flat, and about the
    vertical so the fingers point away from the shoulder (the arm reaches much farther across).
    """
    p_goal = np.asarray(p_goal, dtype=np.float64)
    R = ex.upright_wrist(side, name) if upright else ex.robot_wrist(side)[:3, :3]
    R = ex.face_toward(side, R, p_goal[:2])
    slipped = ex.dropped(side, name)
    hover = ex.wrist_for_object(side, name, p_goal + [0.0, 0.0, above], R)
    if ex.reach_error(side, hover) > 0.01:
        # out of the arm's comfortable reach (a goal across the body): turn the hand about the
        # vertical, and over a container also tip the fingers up (the object sits ~11 cm out along
        # them, so it reaches farther; a tilted object still drops in) or hold it higher
        f = R[:, 2]
        a = np.cross([0.0, 0.0, 1.0], f)
        a = a / max(float(np.linalg.norm(a)), 1e-6)
        cands, ups = [hover], [0.0]
        for up in ((0.0, 0.05) if lean else (0.0,)):
            for pitch in ((0.0, -0.3, -0.6, -0.9, 0.3) if lean else (0.0,)):
                for yaw in (0.0, 0.3, -0.3):
                    if up == 0.0 and pitch == 0.0 and yaw == 0.0:
                        continue
                    Rc = axis_angle_to_matrix([0.0, 0.0, 1.0], yaw) @ axis_angle_to_matrix(a, pitch) @ R
                    cands.append(ex.wrist_for_object(side, name, p_goal + [0.0, 0.0, above + up], Rc))
                    ups.append(up)
        hover = ex.most_reachable(side, cands)
        above += ups[next(i for i, c in enumerate(cands) if c is hover)]
    if not (yield from ex.move(side, hover, scale=0.8, abort=slipped)):
        return False
    yield from ex.hesitate()
    yield from ex.servo_position(side, name, p_goal + [0.0, 0.0, above], 0.8, abort=slipped)  # line it up by eye
    if slipped() or side not in ex.touching(name):
        return False
    # over a container's opening a person lets go as soon as the object is over it, rather than
    # reaching lower (low over a far container is where the arm runs out of reach, measured)
    dropping = drop_tol is not None and float(np.linalg.norm((ex.pos(name) - p_goal)[:2])) <= drop_tol
    if not dropping:
        R = ex.wrist[side][:3, :3]
        down = ex.wrist_for_object(side, name, p_goal, R)
        if not (yield from ex.move(side, down, scale=descend_scale, abort=slipped)):
            return False
    yield from ex.wait(0.1)
    if roll:
        loose = release.copy()
        loose[1:] = 0.55 * CLOSED[1:]
        yield from ex.hand_to(side, loose, 0.3)
        yield from ex.together(ex.move_by(side, (0.0, 0.0, retreat), scale=0.6), ex.hand_to(side, release, 0.6))
        return True
    q = ex.hand[side].copy()
    q[2:] = release[2:]
    yield from ex.hand_to(side, q, 0.4)
    yield from ex.hand_to(side, release, 0.3)
    yield from ex.wait(0.1)
    yield from ex.move_by(side, (0.0, 0.0, retreat), scale=0.6)
    return True


def pick_and_place(ex: Expert, side: str, name: str, goal: Callable[[], np.ndarray], *, hand: np.ndarray = PINCH,
                   lift: float = 0.1, attempts: int = 3, feel: bool = False, depth: float = 0.0,
                   **place_kw: object) -> Script:
    """Grasp, carry and place, re-grasping if the object slips out on the way."""
    for _ in range(attempts):
        if not (yield from grasp(ex, side, name, lift=lift, hand=hand, feel=feel, depth=depth)):
            return False
        if (yield from place(ex, side, name, goal(), **place_kw)):  # type: ignore[arg-type]
            return True
        yield from ex.hand_to(side, PREGRASP, 0.3)
        yield from ex.move_by(side, (0.0, 0.0, 0.06))
    return False


def hold(ex: Expert, seconds: float = 5.0) -> Script:
    yield from ex.wait(seconds)


def release(ex: Expert, side: str, lift: float) -> Script:
    """Let go the way a person does: fingers open first (the thumb stays put), back to the pre-grasp
    shape, then the hand lifts ``lift`` metres straight up, clear of the object."""
    q = ex.hand[side].copy()
    q[2:] = 0.0
    yield from ex.hand_to(side, q, 0.4)
    yield from ex.hand_to(side, PREGRASP, 0.3)
    yield from ex.move_by(side, (0.0, 0.0, lift), scale=0.5)


def half_height(ex: Expert, name: str) -> float:
    return scene_half_height(ex.obj(name)["size"])


def is_ball(ex: Expert, name: str) -> bool:
    return len(ex.obj(name)["size"]) == 1


def task_side(ex: Expert, name: str | None = None) -> str:
    h = str(ex.info["hand"])
    if h in ("left", "right"):
        return h
    y = ex.pos(name)[1] if name else 0.0
    return "left" if y >= 0 else "right"


# ============================================================================ PnP-Easy
def pick_up_object(ex: Expert) -> Script:
    target = ex.info["roles"]["target"]
    side = task_side(ex, target)
    yield from park(ex, other(side))
    ok = yield from grasp(ex, side, target, lift=0.12)
    if ok:
        yield from hold(ex, 2.0)


def place_on_plate(ex: Expert) -> Script:
    target = ex.info["roles"]["target"]
    side = task_side(ex, target)
    yield from park(ex, other(side))
    jitter = ex.rng.normal(0.0, 0.12, 2)

    ball = is_ball(ex, target)  # a pinch cannot hold a ball: wrap it, and let it down from just above

    def goal() -> np.ndarray:
        g = ex.refresh()["goal"]
        c = np.asarray(g["center"], dtype=np.float64)
        return np.array([c[0] + jitter[0] * g["radius"], c[1] + jitter[1] * g["radius"],
                         float(g["surface_z"]) + half_height(ex, target) + 0.004])

    if (yield from pick_and_place(ex, side, target, goal, hand=WRAP if ball else PINCH, roll=ball)):
        yield from hold(ex, 1.5)


# ============================================================================ PnP-Medium
def _drop_goal(ex: Expert, target: str, clearance: float) -> Callable[[], np.ndarray]:
    """Over a container's opening, the object's bottom ``clearance`` above the rim."""
    jitter = ex.rng.normal(0.0, 0.004, 2)

    def goal() -> np.ndarray:
        g = ex.refresh()["goal"]
        c = np.asarray(g["center"], dtype=np.float64)
        return np.array([c[0] + jitter[0], c[1] + jitter[1], float(g["rim_z"]) + half_height(ex, target) + clearance])

    return goal


def place_in_bowl(ex: Expert) -> Script:
    target = ex.info["roles"]["target"]
    side = task_side(ex, target)
    yield from park(ex, other(side))
    # released in the air over the opening: blocks in the full CLOSED wrap (the firmest grasp; the
    # PINCH fixed 5 seeds and broke 6, measured), balls in the WRAP (CLOSED squeezes them out)
    hand = WRAP if is_ball(ex, target) else CLOSED
    # cubes and blocks with the palm 1 cm higher: at the usual height the index, middle and ring
    # fingers stop against the table at ~0.2 rad, the block is held by the thumb and little finger
    # only and squeezed out during the carry (50 seeds: 44 -> 46)
    depth = 0.0 if is_ball(ex, target) else 0.01
    if (yield from pick_and_place(ex, side, target, _drop_goal(ex, target, 0.012), hand=hand, lift=0.12, above=0.06,
                                  retreat=0.08, lean=True, depth=depth)):
        yield from hold(ex, 1.5)


def ball_in_bucket(ex: Expert) -> Script:
    target = ex.info["roles"]["target"]
    side = task_side(ex, target)
    yield from park(ex, other(side))
    tol = float(ex.refresh()["goal"]["inner_radius"]) - half_height(ex, target) - 0.008
    if (yield from pick_and_place(ex, side, target, _drop_goal(ex, target, 0.015), hand=WRAP, lift=0.15, above=0.06,
                                  retreat=0.08, drop_tol=tol, lean=True)):
        yield from hold(ex, 1.5)


# ============================================================================ PnP-Hard
def stack_cubes(ex: Expert) -> Script:
    top = ex.info["roles"]["target"]
    side = task_side(ex, top)
    yield from park(ex, other(side))

    def goal() -> np.ndarray:
        return np.asarray(ex.refresh()["goal"]["center"], dtype=np.float64) + [0.0, 0.0, 0.004]

    if (yield from pick_and_place(ex, side, top, goal, above=0.06, descend_scale=0.3)):
        yield from hold(ex, 1.5)


def pack_two_objects(ex: Expert) -> Script:
    targets = list(ex.info["roles"]["targets"])

    def box_frame() -> tuple[np.ndarray, np.ndarray, dict]:
        g = ex.refresh()["goal"]
        R = ex.rot("box")
        y_box = R[:, 1] if R[1, 1] >= 0 else -R[:, 1]  # the box axis that points left (+y world)
        return ex.pos("box"), y_box, g

    def inside(name: str) -> bool:
        c, _, g = box_frame()
        rel = ex.rot("box").T @ (ex.pos(name) - c)
        hx, hy = (float(v) for v in g["inner_half"])
        return abs(rel[0]) < hx - 0.005 and abs(rel[1]) < hy - 0.005 and ex.pos(name)[2] < float(g["rim_z"])

    # the left target goes into the box's left half with the left hand, the right one likewise; one
    # already in the box is left alone (after a retry too: a person does not take it out again)
    order = sorted(targets, key=lambda n: -ex.pos(n)[1])
    for k, name in enumerate(order):
        side = "left" if k == 0 else "right"
        if inside(name):
            continue
        mate = order[1 - k]

        def goal(side: str = side, name: str = name, mate: str = mate) -> np.ndarray:
            c, y_box, g = box_frame()
            hy = float(g["inner_half"][1])
            s = 1.0 if side == "left" else -1.0
            if inside(mate):  # the free half, away from what is already in the box
                s = -1.0 if float(np.dot(ex.pos(mate) - c, y_box)) > 0 else 1.0
            p = c + s * 0.45 * hy * y_box
            return np.array([p[0], p[1], float(g["rim_z"]) + half_height(ex, name) + 0.012])

        # cubes and blocks with the palm 5 mm higher (as in place_in_bowl; 50 seeds: 41 -> 42, with
        # 1 cm 39): fixed seeds 8, 9, 13, 25, 41, 45, broke 2, 4, 14, 17, 34. Balls in the WRAP: in
        # CLOSED 17 of the 19 carries that lost the object were balls squeezed out toward the palm
        # (the ball then lands on or by the box and the re-grasp shoves the box); 50 seeds: 42 -> 45
        ball = is_ball(ex, name)
        yield from pick_and_place(ex, side, name, goal, hand=WRAP if ball else CLOSED, lift=0.12, above=0.05,
                                  lean=True, depth=0.0 if ball else 0.005)
        yield from park(ex, side, dx=-0.04, dy=0.08, relative=True)
    yield from hold(ex, 1.5)


# ============================================================================ Non-prehensile
def hand_frame(fingers: np.ndarray, back: np.ndarray) -> np.ndarray:
    """Wrist rotation with the fingers along ``fingers`` and the back of the hand toward ``back``."""
    return wrist_rotation(np.asarray(fingers, dtype=np.float64), np.asarray(back, dtype=np.float64))


def tip_offset(ex: Expert, side: str, hand: np.ndarray, finger: int) -> np.ndarray:
    """A fingertip's position in the wrist frame for a hand shape (the robot's hand FK)."""
    if "fk" not in ex.notes:
        from services.controller.hand import HandFK

        ex.notes["fk"] = HandFK()
    return ex.notes["fk"].tips(side, hand)[finger]


def push_to_target(ex: Expert) -> Script:
    """Slide the block across the table with the flat of the fingers (fingers pointing down)."""
    roles = ex.info["roles"]
    block, zone = roles["target"], roles["goal_zone"]
    side = task_side(ex, block)
    yield from park(ex, other(side))
    yield from push_object(ex, side, block, lambda: ex.pos(zone)[:2])
    yield from hold(ex, 1.0)


def push_object(ex: Expert, side: str, block: str, to: Callable[[], np.ndarray], tries: int = 3, tol: float = 0.015,
                done: Callable[[], bool] | None = None) -> Script:
    """Push ``block`` along the table until its centre is within ``tol`` of ``to()`` (xy)."""
    half = ex.obj(block)["size"]
    for _ in range(tries):
        if done is not None and done():
            break
        b, z = ex.pos(block), np.asarray(to(), dtype=np.float64)
        d = z[:2] - b[:2]
        dist = float(np.linalg.norm(d))
        if dist < tol:
            break
        d /= dist
        d3 = np.array([d[0], d[1], 0.0])
        reach = float(np.max(np.abs(ex.rot(block)[:2, :2].T @ d))) * max(half[0], half[1]) + 0.0095 + 0.012
        tip_z = TABLE_Z + 0.012 + ex.uniform(0.0, 0.004)
        p_tip = np.array([b[0] - d[0] * (reach + 0.02), b[1] - d[1] * (reach + 0.02), tip_z])
        mid = tip_offset(ex, side, OPEN, 2)  # the middle fingertip: the centre of the pushing edge
        travel = d3 * (dist + 0.02)
        best = None
        # fingers down, leaning along or against the push (raking) and sideways; palm or back of
        # the hand does the pushing. Judged at both ends of the stroke: a stroke that starts within
        # reach can end outside it (the block then stops short, measured)
        for lean in (0.0, 0.5, -0.5):
            for tilt in (0.0, 0.4, -0.4, -0.8, 0.8):
                for sgn in (1.0, -1.0):
                    f = np.array([d[0] * np.sin(tilt), d[1] * np.sin(tilt), -np.cos(tilt)])
                    f = axis_angle_to_matrix(d3, lean) @ f
                    R = hand_frame(f, -sgn * d3)
                    C = make_transform(R, p_tip - R @ mid)
                    E = C.copy()
                    E[:3, 3] += travel
                    e = ex.reach_error(side, C) + ex.reach_error(side, E) + 0.002 * abs(lean)
                    if best is None or e < best[0]:
                        best = (e, C)
                if best[0] < 0.004:
                    break
            if best[0] < 0.004:
                break
        W = best[1]
        above = W.copy()
        above[2, 3] += 0.08
        yield from ex.move(side, above, hand=OPEN)
        yield from ex.hesitate()
        yield from ex.move(side, W, scale=0.5)
        overshoot = ex.uniform(0.0, 0.01)
        goal = W.copy()
        goal[:3, 3] += d3 * (dist + 0.02 + overshoot)
        yield from ex.move(side, goal, scale=0.25)
        yield from ex.wait(0.2)
        back = goal.copy()
        back[:3, 3] -= d3 * 0.03
        yield from ex.move(side, back, scale=0.5)
        back[2, 3] += 0.08
        yield from ex.move(side, back, scale=0.6)
        yield from ex.wait(0.3)


def press_button(ex: Expert) -> Script:
    """Point with the index finger and press the named button straight down."""
    target = ex.info["roles"]["target"]
    side = task_side(ex, target)
    yield from park(ex, other(side))
    g = ex.refresh()["goal"]
    top = np.asarray(g["press_point"], dtype=np.float64)
    hd0 = ex.face_toward(side, np.eye(3), top[:2])[:, 0]  # a comfortable heading
    p0 = ex.uniform(55.0, 65.0)
    tip = tip_offset(ex, side, POINT, 1)

    def pointing(turn: float, pitch_deg: float) -> np.ndarray:
        hd = axis_angle_to_matrix([0.0, 0.0, 1.0], turn) @ hd0
        pitch = np.radians(pitch_deg)
        fingers = np.array([np.cos(pitch) * hd[0], np.cos(pitch) * hd[1], -np.sin(pitch)])
        back = np.array([np.sin(pitch) * hd[0], np.sin(pitch) * hd[1], np.cos(pitch)])
        R = hand_frame(fingers, back)
        return make_transform(R, top + [0.0, 0.0, 0.002] - R @ tip)

    # the arm's comfortable way to point at it: a person turns or steepens the hand when the
    # natural pose does not get the fingertip there (buttons across the body, far out)
    cands = [pointing(0.0, p0)] + [pointing(turn, p) for p in (p0, 75.0, 45.0) for turn in (0.35, -0.35, 0.7, -0.7)
                                   ] + [pointing(0.0, 75.0), pointing(0.0, 45.0)]
    W = ex.most_reachable(side, cands)
    above = W.copy()
    above[2, 3] += 0.06
    yield from ex.approach(side, above, W, hand=POINT, slow_scale=0.4)
    press = W.copy()
    press[2, 3] -= float(g["travel"]) + 0.004
    yield from ex.move(side, press, duration=0.4)
    yield from ex.wait(0.3)
    yield from ex.move(side, above, scale=0.6)
    yield from hold(ex, 1.0)


def close_laptop(ex: Expert) -> Script:
    """Come down behind the open lid's top edge, then ride the lid shut with the flat hand (a lid
    open past upright is first hooked over its top edge and pulled toward the body, ``_hook_lid``).

    The hand is placed against the lid's outer face with the fingers pointing along it toward the
    hinge; it then rotates rigidly with the lid about the hinge axis, pulling the lid toward the
    body past upright and laying it most of the way down (gravity closes the rest). The hand and
    the contact point are chosen by what the arm can reach at both ends of the arc."""
    g = ex.refresh()["goal"]
    hinge = np.asarray(g["hinge_pos"], dtype=np.float64)
    Rb = ex.rot("laptop")
    ax, ay, az = Rb[:, 0], Rb[:, 1], Rb[:, 2]
    L = 0.16
    phi0 = float(g["angle"])
    hooked = phi0 > np.pi / 2 + 0.05
    if hooked:
        # open past upright: first hook the fingers over the top edge and pull it toward the body
        yield from _hook_lid(ex, hinge, ax, ay, az, L, phi0)
        g = ex.refresh()["goal"]
        phi0 = float(g["angle"])
    phi_end = ex.uniform(0.25, 0.4)

    def hand_at(side: str, phi: float, reach: float, gap: float, turn: float = 0.0) -> np.ndarray:
        mid = tip_offset(ex, side, OPEN, 2)
        along = -np.cos(phi) * ax + np.sin(phi) * az  # hinge -> top edge
        normal = np.sin(phi) * ax + np.cos(phi) * az  # the lid's outer face
        # fingers toward the hinge (turned about the face normal by ``turn``), palm on the outer face
        f = axis_angle_to_matrix(normal, turn) @ -along
        R = hand_frame(f, normal)
        tip = hinge + along * reach + normal * (0.0095 + gap)
        return make_transform(R, tip - R @ mid)

    # a lid open past upright is reached over its top: the arm cannot get the hand far behind it
    # with the fingers straight down, so the hand may also lie turned across the lid near the top
    best = None
    for side in ("left", "right"):
        for turn in (0.0, 0.5, -0.5, 1.0, -1.0, 1.5, -1.5):
            for reach in (0.5 * L, 0.35 * L, 0.65 * L, 0.8 * L):
                e = (ex.reach_error(side, hand_at(side, phi0, reach, 0.01, turn))
                     + ex.reach_error(side, hand_at(side, phi_end, reach, 0.0, turn)))
                if phi0 > np.pi / 2 + 0.1:
                    e += ex.reach_error(side, hand_at(side, np.pi / 2, reach, 0.0, turn))
                if best is None or e < best[0]:
                    best = (e, side, reach, turn)
            if best is not None and best[0] < 0.01:
                break
        if best is not None and best[0] < 0.01:
            break
    assert best is not None
    _, side, reach, turn = best
    # after a hook the other hand may have worked: park it from where it is (as the demonstrations did)
    yield from park(ex, other(side), relative=hooked)
    start = hand_at(side, phi0, reach, 0.012, turn)
    high = start.copy()  # above and behind the contact, but not so high that the arm cannot get there
    high[2, 3] += 0.06
    high[:3, 3] += (np.sin(phi0) * ax + np.cos(phi0) * az) * 0.04
    yield from ex.move(side, high, hand=OPEN)
    yield from ex.hesitate()
    yield from ex.move(side, start, scale=0.5)
    for phi in np.linspace(phi0, phi_end, 16):
        yield from ex.move(side, hand_at(side, float(phi), reach, -0.003, turn), duration=0.16)
    yield from ex.wait(0.2)
    yield from ex.move_by(side, (0.0, 0.0, 0.1), scale=0.6)
    yield from ex.until(lambda: float(ex.refresh()["goal"]["angle"]) < 0.1, 1.5)
    yield from hold(ex, 0.5)


#: fingers curled to a hook (about 60 deg at both joints), thumb open on the back of the hand
HOOK = np.array([0.0, 0.0, 1.0, 1.0, 1.0, 1.0])


def _hook_lid(ex: Expert, hinge: np.ndarray, ax: np.ndarray, ay: np.ndarray, az: np.ndarray, L: float,
              phi0: float) -> Script:
    """A lid open past upright: the palm comes down flat just above its top edge, fingers pointing
    out over the edge (away from the body); the fingers curl down behind the lid and the hand,
    rotating rigidly with the lid about the hinge, pulls it toward the body to well short of upright.
    A hand laid flat on the outer face would have to reach far behind a leaning lid (and, coming
    from the front, runs into it)."""
    phi_mid = ex.uniform(1.05, 1.15)

    def hook_at(phi: float, lat: float, up: float = 0.0) -> np.ndarray:
        along = -np.cos(phi) * ax + np.sin(phi) * az  # hinge -> top edge
        normal = np.sin(phi) * ax + np.cos(phi) * az  # the lid's outer face
        R = hand_frame(normal, along)  # fingers out over the edge, palm toward the edge
        # the knuckles 7 cm past the outer face, the palm 1.4 cm above the top edge (the curled
        # fingers then lie ~1 cm behind the outer face, their tips ~6 cm down the lid)
        p = hinge + along * (L + 0.03 + up) - normal * 0.073 + ay * lat
        return make_transform(R, p)

    best = None
    for side in ("left", "right"):
        s = 1.0 if side == "left" else -1.0
        for lat in (0.0, 0.04, -0.04, 0.07, -0.07):
            e = (ex.reach_error(side, hook_at(phi0, s * lat, 0.06))
                 + ex.reach_error(side, hook_at(phi0, s * lat))
                 + ex.reach_error(side, hook_at(phi_mid, s * lat)))
            if best is None or e < best[0]:
                best = (e, side, s * lat)
    assert best is not None
    _, side, lat = best
    yield from park(ex, other(side))
    high = hook_at(phi0, lat, 0.06)
    high[2, 3] += 0.03
    yield from ex.move(side, high, hand=OPEN)
    yield from ex.hesitate()
    yield from ex.move(side, hook_at(phi0, lat), scale=0.5)
    yield from ex.hand_to(side, HOOK)
    for phi in np.linspace(phi0, phi_mid, 12):
        yield from ex.move(side, hook_at(float(phi), lat), duration=0.12)
    yield from ex.wait(0.2)
    yield from ex.hand_to(side, OPEN)
    up = ex.wrist[side].copy()
    up[:3, 3] += (-np.cos(phi_mid) * ax + np.sin(phi_mid) * az) * 0.05
    yield from ex.move(side, up, scale=0.6)


def open_drawer(ex: Expert) -> Script:
    """Lay the fingers on top of the drawer's handle bar, lean on it, and drag it out by friction.

    The hand comes in level from the front (the other drawer's handle is right above the bottom
    one, so a hand coming down from above would land on it)."""
    g = ex.refresh()["goal"]
    side = task_side(ex, ex.info["roles"]["target"])
    yield from park(ex, other(side))
    handle = np.asarray(g["handle_pos"], dtype=np.float64)
    pull = np.asarray(g["pull_dir"], dtype=np.float64)
    pull[2] = 0.0
    pull /= np.linalg.norm(pull)
    tip = tip_offset(ex, side, OPEN, 2)
    cands = []
    for dip in (0.0, 0.08, -0.08):  # fingers level toward the cabinet (the back of the hand clears the bar above)
        f = np.array([-pull[0] * np.cos(dip), -pull[1] * np.cos(dip), -np.sin(dip)])
        R = hand_frame(f, [0.0, 0.0, 1.0])
        # the bar sits under the distal pads, 1.5 cm short of the fingertip
        contact = handle + [0.0, 0.0, 0.007 + 0.0095] - f * 0.0
        p_tip = contact + f * 0.015
        cands.append(make_transform(R, p_tip - R @ tip))
    W = ex.most_reachable(side, cands)
    away = W.copy()  # first in front of the cabinet at the handle's height, well clear of it
    away[:3, 3] += pull * 0.2 + [0.0, 0.0, 0.01]
    # back toward the body first, above the cabinet, then down in front of it: coming down and back
    # in one sweep, the fingers hook the upper drawer's handle and drag it open (measured)
    high = away.copy()
    high[2, 3] = max(float(ex.wrist[side][2, 3]), float(away[2, 3]) + 0.12)
    yield from ex.move(side, high, hand=OPEN)
    yield from ex.move(side, away, scale=0.8)
    front = W.copy()
    front[:3, 3] += pull * 0.05 + [0.0, 0.0, 0.008]
    yield from ex.move(side, front, scale=0.6)
    yield from ex.hesitate()
    level = W.copy()
    level[2, 3] += 0.008
    yield from ex.move(side, level, scale=0.4)
    press = W.copy()
    press[2, 3] -= 0.006  # lean on the bar: the friction is what pulls
    yield from ex.move(side, press, duration=0.4)
    out = press.copy()
    out[:3, 3] += pull * ex.uniform(0.11, 0.125)
    yield from ex.move(side, out, scale=0.25)
    yield from ex.wait(0.2)
    up = out.copy()
    up[2, 3] += 0.03
    up[:3, 3] += pull * 0.03
    yield from ex.move(side, up, scale=0.6)
    yield from hold(ex, 1.0)


# ============================================================================ Reorient
def turned_about(W: np.ndarray, point: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Pose ``W`` rotated by the world rotation ``R`` about ``point`` (what a held object's turn
    does to the wrist holding it)."""
    T = np.eye(4)
    T[:3, :3] = R @ W[:3, :3]
    T[:3, 3] = point + R @ (W[:3, 3] - point)
    return T


def rotate_about(ex: Expert, side: str, point: np.ndarray, axis: np.ndarray, angle: float, steps: int = 12,
                 step_time: float = 0.12) -> Script:
    """Turn the wrist about a world axis through ``point`` (a held object's centre), in steps."""
    W0 = ex.wrist[side].copy()
    for k in range(1, steps + 1):
        W = turned_about(W0, point, axis_angle_to_matrix(axis, angle * k / steps))
        yield from ex.move(side, W, duration=step_time)


# upright_bottle: the hand pinches the lying bottle from above, palm on it (2 cm lower than the
# usual top grasp: no room for the bottle to roll in the hand as the fingers close)
_UB_PALM_DOWN = 0.02
#: where along the bottle the hand may grasp (centre + k * half height toward the cap); the
#: first is preferred: near the shoulder the hand sets the bottle's tilt with the base on the table
_UB_GRASP_ALONG = (0.5, 0.0, -0.4)
#: headings off square across the bottle (rad): a bottle pointing straight away from the shoulder
#: has both square headings out of the wrist's range (5-14 cm reach error at the grasp, measured)
_UB_HEADING_SLACK = (0.0, 0.3, -0.3, 0.5, -0.5)
#: a heading off square puts the bottle across the hand at a slant. Slanted so that it runs nearer
#: the wrist at the thumb's end, the thumb found no finger opposite (it pinched against the little
#: finger alone) and the bottle turned or slid out: 10 of those 13 seeds failed, 3 of the 14
#: slanted the other way (50 seeds). There the hand goes back along its fingers by this much (m)
#: per unit of slant (tan of the bottle's angle to the knuckle line), so that the thumb's end lies
#: where the index finger meets it: thumb and all four pads on the bottle (36 -> 40/50)
_UB_SKEW_SHIFT = 0.03
#: swings about the base end before the tip-up (rad): planned, and the small correction after the
#: close (the fingers turn the bottle by up to ~40 deg as they close)
_UB_TURNS = np.radians([0.0, 45.0, -45.0, 70.0, -70.0, 95.0, -95.0, 120.0, -120.0])
_UB_FIXES = (0.0, 0.35, -0.35, 0.7, -0.7)
#: the extra cost (m of reach error) of a swing over ``_UB_CAP_SWING_MAX`` (rad) with a slanted
#: grasp that has the thumb at the cap end (see the plan)
_UB_CAP_SWING_COST = 0.02
_UB_CAP_SWING_MAX = np.radians(50.0)
#: the tip-up, followed with the controller's table keep-off, ending this far (m) out of reach is
#: done with the hand turning about the bottle's axis on the way (by one of ``_UB_TWISTS``, rad),
#: where that is at least ``_UB_TWIST_GAIN`` nearer. A hand slanted 0.5 rad with its fingers toward
#: the cap ends the tip-up with them 27 deg up and the forearm low: the reach sense without the
#: keep-off called it reachable (0.1-0.3 cm), but the arm stopped on the keep-off with the wrist
#: 7 cm above the wish and lifted the bottle off the table at a 22-26 deg tilt (seeds 9, 38, 42;
#: 9-10 cm with the keep-off, 2-4 cm with a 30-60 deg twist)
_UB_TABLE_SHORT = 0.03
_UB_TWISTS = (-0.5, 0.5, -1.0, 1.0)
_UB_TWIST_GAIN = 0.02
#: a tip-up ending further than this from upright (rad) tips on from where the bottle is
_UB_TIP_ON = np.radians(25.0)
#: letting go: the hand opens slowly (s); opening in 0.5 s kicked a standing bottle over (50 seeds:
#: 0.5 s 30, 1.2 s 32, 2.0 s 35, 2.5 s 34, 3.0 s 34)
_UB_OPEN_TIME = 2.0
#: where the opened hand's thumb is still pressed on the standing bottle, the hand goes this much
#: further (m) on the thumb's side before lifting
_UB_AWAY_MORE = 0.025
#: ... when the thumb's flex still stands this far (rad) from the open 0
_UB_THUMB_STUCK = 0.5
#: the bottle's turn in the closing hand beyond which it is grasped again (50 seeds: none 35,
#: 12 deg 33, 20/25/30 deg 37)
_UB_REGRASP_TURN = np.radians(25.0)


def _tip_up_plan(ex: Expert, side: str, bottle: str, radius: float, hh: float) -> tuple[np.ndarray, float, float]:
    """Choose the grasp and the swing on the table for tipping a lying bottle up about its base.

    Candidates: top grasps across the bottle at a few places along it and headings, each after
    swinging the bottle about its base end by ``turn`` first (0 when the cap already points where
    the tip-up can reach: the hand would end up behind the bottle otherwise). Cost: the arm's reach
    error at the grasp, after the swing and at the end of the tip-up, plus a little per radian of
    swing and of heading off square. Returns (grasp wrist pose, turn, grasp place along the axis)."""
    axis = ex.rot(bottle)[:, 2]
    psi = float(np.arctan2(axis[1], axis[0]))
    a0 = np.array([np.cos(psi), np.sin(psi), 0.0])
    c0 = ex.pos(bottle)
    base = c0 - a0 * hh
    base[2] = TABLE_Z
    z = np.array([0.0, 0.0, 1.0])
    best, best_cost = (np.eye(4), 0.0, 0.0), np.inf
    for along in _UB_GRASP_ALONG:
        for heading in [psi + s * np.pi / 2 + d for s in (1.0, -1.0) for d in _UB_HEADING_SLACK]:
            p, R = top_grasp_flange_pose(c0 + a0 * along * hh, radius - _UB_PALM_DOWN, heading)
            G = ex.flange_to_wrist(make_transform(R, p))
            a = G[:3, :3].T @ axis  # the bottle's axis in the hand: y across the palm, z along the fingers
            if a[2] * a[1] * rm.thumb_sign(side) < -1e-3:
                # slanted nearer the wrist at the thumb's end: the hand goes back along its fingers
                f = G[:3, 2].copy()
                f[2] = 0.0
                f /= max(float(np.linalg.norm(f)), 1e-9)
                G = G.copy()
                G[:3, 3] -= f * _UB_SKEW_SHIFT * abs(a[2] / max(abs(a[1]), 1e-3))
            e0 = (ex.reach_error(side, G) + 0.01 * abs(along - _UB_GRASP_ALONG[0])
                  + 0.02 * abs((heading - psi) % np.pi - np.pi / 2))
            # slanted with the thumb at the cap end, the thumb pad lies past the cap's end after the
            # close (1.2-1.3 half heights from the centre at 0.3 rad off square, 1.9-2.1 at 0.5) and
            # presses on its end face; in a long swing it stalls there (flex 0.07 of 1.3, 16 N) and
            # the bottle pops out (seeds 1, 15, 27, 34): such swings cost a little extra, so that the
            # other heading sign, thumb at the base end, is taken where it reaches nearly as well
            thumb_cap = a[1] * rm.thumb_sign(side) > 0.0 and abs(a[2]) > 0.2 * abs(a[1])
            for turn in _UB_TURNS:
                e = e0 + 0.02 * abs(turn)
                if thumb_cap and abs(turn) > _UB_CAP_SWING_MAX:
                    e += _UB_CAP_SWING_COST
                if e > best_cost:
                    continue
                Rz = axis_angle_to_matrix(z, turn)
                T = turned_about(G, base, Rz)
                if turn != 0.0:
                    e += ex.reach_error(side, T)
                if e > best_cost:
                    continue
                e += ex.reach_error(side, _tip_motion(Rz @ axis, base + Rz @ (c0 - base), hh, radius, T)[3])
                if e < best_cost:
                    best, best_cost = (G, float(turn), along), e
    return best


def _tip_path(W: np.ndarray, u: np.ndarray, p: np.ndarray, hh: float, radius: float, twist: float = 0.0,
              steps: int = 16) -> list[np.ndarray]:
    """The wrist poses of the tip-up (:func:`_tip_motion`) in ``steps`` steps, the hand also turning
    by ``twist`` (rad) about the bottle's own axis on the way: the bottle is round, so the twist
    leaves where it goes unchanged but not where the forearm goes."""
    pivot, n, tip, _ = _tip_motion(u, p, hh, radius, W)
    b = p - u * hh
    out = []
    for k in range(1, steps + 1):
        R = axis_angle_to_matrix(n, tip * k / steps)
        Wk = turned_about(W, pivot, R)
        if twist != 0.0:
            Wk = turned_about(Wk, pivot + R @ (b - pivot), axis_angle_to_matrix(R @ u, twist * k / steps))
        out.append(Wk)
    return out


def _tip_motion(u: np.ndarray, p: np.ndarray, hh: float, radius: float,
                W: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """The tip-up of a bottle lying along ``u`` (cap direction) with centre ``p``, held at wrist
    pose ``W``: (pivot: the base's lowest rim point on the table, axis, angle, final wrist pose)."""
    z = np.array([0.0, 0.0, 1.0])
    down = -z + u * u[2]
    pivot = p - u * hh + radius * down / max(float(np.linalg.norm(down)), 1e-9)
    pivot[2] = TABLE_Z
    n = np.cross(u, z)
    n /= max(float(np.linalg.norm(n)), 1e-9)
    tip = float(np.arccos(np.clip(u[2], -1.0, 1.0)))
    return pivot, n, tip, turned_about(W, pivot, axis_angle_to_matrix(n, tip))


def upright_bottle(ex: Expert) -> Script:
    """Tip the lying bottle up about the rim of its base, as a person stands a fallen bottle up.

    The hand pinches the bottle from above, palm on it, and lifts the cap end through a quarter
    turn while the base stays on the table, rolling the wrist from palm-down to palm-forward
    (carrying it and rolling the wrist in the air was out of the arm's reach: 2/50). A cap pointing
    back at the robot would put the hand behind the standing bottle, so the bottle is first swung
    round on the table about its base end, in the same grip. It is never let go lying down: a
    lying cylinder rolls away at the slightest push (25 cm after one release, measured). Then the
    hand, watching the bottle, sets it down and straightens it over its base (pressing down a
    little, so that the base pivots instead of sliding), and lets go slowly on the thumb's side:
    the opposed thumb stays pressed on the bottle when the hand opens and, drawn straight back, or
    opened fast, tipped it over."""
    bottle = ex.info["roles"]["target"]
    side = task_side(ex, bottle)
    yield from park(ex, other(side))
    radius, hh = (float(v) for v in ex.obj(bottle)["size"])
    z = np.array([0.0, 0.0, 1.0])
    regrasped = False
    for _ in range(4):
        if ex.time_left() < 8.0 or ex.pos(bottle)[2] < TABLE_Z - 0.05:  # out of time, or off the table
            return
        G, turn, along = _tip_up_plan(ex, side, bottle, radius, hh)
        pre = G.copy()
        pre[2, 3] += ex.uniform(*ex.style.approach_height)
        yield from ex.move(side, pre, hand=PREGRASP)
        yield from ex.hesitate()
        axis0 = ex.rot(bottle)[:, 2].copy()
        yield from ex.move(side, G, scale=0.5)
        yield from ex.hand_to(side, PINCH)
        yield from ex.wait(0.1)
        if not regrasped and float(ex.rot(bottle)[:, 2] @ axis0) < np.cos(_UB_REGRASP_TURN):
            # the closing fingers turned it far across the hand: a weak, skewed grip for the
            # tip-up; let go and grasp it again, once
            regrasped = True
            yield from ex.hand_to(side, PREGRASP, 0.4)
            yield from ex.move_by(side, (0.0, 0.0, 0.03), scale=0.5)
            continue
        if turn != 0.0:
            # swing the cap end round, the base end sliding on the table as the pivot: the grip
            # only pushes (turned about the grip, the base's friction twisted the bottle out of it)
            b = ex.pos(bottle) - ex.rot(bottle)[:, 2] * hh
            yield from ex.move_by(side, (0.0, 0.0, 0.01), scale=0.5)
            yield from rotate_about(ex, side, b, z, turn, steps=14, step_time=0.12)
            yield from ex.move_by(side, (0.0, 0.0, -0.009), scale=0.5)
        # tip it up about how it lies now; if that would end out of reach, swing it a little first
        u, p_b = ex.rot(bottle)[:, 2], ex.pos(bottle)
        b = p_b - u * hh
        b[2] = TABLE_Z
        fix, fix_cost = 0.0, np.inf
        for f in _UB_FIXES:
            Rz = axis_angle_to_matrix(z, f)
            W = turned_about(ex.wrist[side], b, Rz)
            e = ex.reach_error(side, _tip_motion(Rz @ u, b + Rz @ (p_b - b), hh, radius, W)[3]) + 0.01 * abs(f)
            if e < fix_cost:
                fix, fix_cost = f, e
            if f == 0.0 and e < 0.01:
                break
        if fix != 0.0:
            yield from rotate_about(ex, side, b, z, fix, steps=8, step_time=0.12)
            u, p_b = ex.rot(bottle)[:, 2], ex.pos(bottle)
        # the reach sense has no table keep-off: followed with it, a tip-up can end far short (the
        # arm stops on the keep-off and the hand lifts the bottle off the table instead); then the
        # hand also turns about the bottle's axis on the way, as far as brings the end in reach
        W0 = ex.wrist[side].copy()
        twist, twist_cost = 0.0, ex.path_reach_error(side, [W0] + _tip_path(W0, u, p_b, hh, radius))
        if twist_cost > _UB_TABLE_SHORT:
            for t in _UB_TWISTS:
                e = ex.path_reach_error(side, [W0] + _tip_path(W0, u, p_b, hh, radius, t)) + 0.01 * abs(t)
                if e < twist_cost - _UB_TWIST_GAIN:
                    twist, twist_cost = t, e
        for W in _tip_path(W0, u, p_b, hh, radius, twist):
            yield from ex.move(side, W, duration=0.2)
        yield from ex.wait(0.2)
        for _ in range(2):
            # a bottle slanted across the hand squares up in the grip on the way up and ends the
            # tip-up well short (28 deg, seeds 9 and 42 with the twist, the hand on its wish): tip
            # on from where it is, if the arm can
            u, p_b = ex.rot(bottle)[:, 2], ex.pos(bottle)
            if u[2] > np.cos(_UB_TIP_ON):
                break
            W0 = ex.wrist[side].copy()
            rest = _tip_path(W0, u, p_b, hh, radius, steps=6)
            e = ex.path_reach_error(side, [W0] + rest)
            if e > _UB_TABLE_SHORT:
                break
            for W in rest:
                yield from ex.move(side, W, duration=0.2)
            yield from ex.wait(0.2)
        # watch it: set it down (the grip may have lifted it) and move the hand over the base
        lever = (1.0 + along) * hh
        for _ in range(6):
            u = ex.rot(bottle)[:, 2]
            # the base rim's lowest point over the table (a tilted bottle rests on its rim)
            gap = float(ex.pos(bottle)[2] - u[2] * hh - radius * np.sqrt(max(0.0, 1.0 - u[2] ** 2)) - TABLE_Z)
            if gap > 0.008:
                yield from ex.move_by(side, (0.0, 0.0, -(gap - 0.002)), scale=0.4)
            elif u[2] < np.cos(np.radians(2.0)):
                # pressing down a little: the base must grip the table to pivot, not slide along
                yield from ex.move_by(side, (z - u) * lever * 1.5 * np.array([1.0, 1.0, 0.0]) - 0.006 * z, duration=0.4)
            else:
                break
            yield from ex.wait(0.15)
        standing = ex.rot(bottle)[2, 2] > np.cos(np.radians(12.0))
        # let go on the thumb's side while opening, then lift the hand clear
        d = ex.geom_position(f"{side}_thumb_pad") - ex.pos(bottle)
        d[2] = 0.0
        away = ex.wrist[side].copy()
        away[:3, 3] += 0.025 * d / max(float(np.linalg.norm(d)), 1e-9)
        yield from ex.together(ex.hand_to(side, PREGRASP, _UB_OPEN_TIME), ex.move(side, away, duration=_UB_OPEN_TIME))
        if ex.hand_actual(side)[1] > _UB_THUMB_STUCK and ex.rot(bottle)[2, 2] > np.cos(np.radians(12.0)):
            # the thumb stayed pressed on the standing bottle as the hand opened (7-9 N, its flex at
            # 1.0 of the 0 asked; seed 27): lifting then dragged the bottle over, so the hand first
            # goes further on the thumb's side
            yield from ex.move_by(side, _UB_AWAY_MORE * d / max(float(np.linalg.norm(d)), 1e-9), duration=0.6)
        yield from ex.move_by(side, (0.0, 0.0, 0.1), scale=0.6)
        yield from ex.move_by(side, ex.wrist[side][:3, 0] * 0.05, scale=0.6)
        if standing:
            yield from hold(ex, 1.5)
            return


def side_grasp(ex: Expert, side: str, centre: np.ndarray, radius: float, *, fingers_first: bool = True) -> np.ndarray:
    """Wrist pose of a side grasp: palm facing ``centre`` horizontally, fingers level around it.

    The palm faces the cup from where the wrist is, turned as the arm reaches best. If that puts the
    thumb below the palm, the hand is instead turned thumb up, fingers pointing away from the
    shoulder (the comfortable heading), turned as the arm reaches best. With the thumb down the open
    thumb points at the table (~9 cm out from the palm's middle) and the grasp pushed the cup away
    or knocked it over in 8 of the 10 thumb-down seeds of 50 (seeds 28, 32: the thumb pad on the cup
    as it tipped). The comfortable thumb-up heading for every seed gave 32 of 50 instead of 38
    (seed 2: the hand, coming in from the cup's outer side, lifted the bowl there)."""

    def candidates(u: np.ndarray, turns: tuple[float, ...], ups: tuple[float, ...]) -> list[np.ndarray]:
        out = []
        for turn in turns:
            uu = axis_angle_to_matrix([0.0, 0.0, 1.0], turn) @ u
            for up in ups:
                x = -uu  # back of the hand away from the object
                y = np.array([0.0, 0.0, up])
                z = np.cross(x, y)
                R = np.stack([x, y, z], axis=-1)
                gp = np.asarray(rm.grasp_point(radius))
                F = make_transform(R, centre - R @ gp)
                out.append(ex.flange_to_wrist(F))
        return out

    sh_xy = ex.robot_wrist(side)[:2, 3]
    u = np.array([centre[0] - sh_xy[0], centre[1] - sh_xy[1], 0.0])
    u /= np.linalg.norm(u)
    ts = rm.thumb_sign(side)
    G = ex.most_reachable(side, candidates(u, (0.0, 0.35, -0.35, 0.7, -0.7), (1.0, -1.0)))
    if G[2, 1] * ts > 0:  # the thumb (wrist +y for a left hand, -y for a right one) is up
        return G
    h = grasp_heading(side, centre[:2])
    u = ts * np.array([np.sin(h), -np.cos(h), 0.0])  # fingers along h with the thumb up
    return ex.most_reachable(side, candidates(u, (0.0, 0.3, -0.3, 0.6, -0.6, 0.9, -0.9), (ts,)))


def pour_into_bowl(ex: Expert) -> Script:
    """Side-grasp the cup, carry it over the bowl, tip it out away from the palm, set it back upright."""
    # tip angle (rad): at 2.2 (126 deg) a ball can rest against the thumb pad, which lies over the
    # cup's mouth in this grasp, and stay in (seeds 1, 11); 50 seeds: 2.2 -> 43, 2.4 -> 45,
    # 2.6 -> 47, 2.8 -> 46
    TIP = 2.6
    cup = ex.info["roles"]["target"]
    side = task_side(ex, cup)
    yield from park(ex, other(side))
    outer = 0.027 + 0.006
    for _ in range(2):
        base = ex.pos(cup)
        centre = base + [0.0, 0.0, 0.042]
        G = side_grasp(ex, side, centre, outer)
        back = G.copy()
        back[:3, 3] += G[:3, 0] * 0.07 + [0.0, 0.0, 0.03]  # back of the hand points away from the cup
        yield from ex.move(side, back, hand=PREGRASP)
        yield from ex.hesitate()
        yield from ex.move(side, G, scale=0.5)
        yield from ex.hand_to(side, CLOSED)
        yield from ex.wait(0.1)
        z0 = float(ex.pos(cup)[2])
        yield from ex.move_by(side, (0.0, 0.0, 0.12), scale=0.5)
        if lifted(ex, side, cup, z0, 0.06):
            break
        yield from ex.hand_to(side, PREGRASP, 0.3)
        yield from ex.move(side, back, scale=0.6)
    else:
        return
    g = ex.refresh()["goal"]
    bowl = np.asarray(g["center"], dtype=np.float64)
    W = ex.robot_wrist(side)
    c_now = ex.pos(cup) + ex.rot(cup)[:, 2] * 0.042
    cupax = ex.rot(cup)[:, 2]
    # the carry pose, turned about the vertical through the cup (it stays upright) to what the arm
    # can reach both upright over the bowl and tipped: a bowl across the body is out of reach with
    # the grasp's own heading (the cup stopped 10+ cm short and swung away while tipping, measured)
    best = None
    for yaw in (0.0, 0.3, -0.3, 0.6, -0.6, 0.9, -0.9):
        Rz = axis_angle_to_matrix([0.0, 0.0, 1.0], yaw)
        Wy = make_transform(Rz @ W[:3, :3], c_now + Rz @ (W[:3, 3] - c_now))
        out_y = -Wy[:3, 0]  # from the palm toward the cup: the side the cup tips to
        tc = np.array([bowl[0], bowl[1], float(g["rim_z"]) + 0.11]) - out_y * 0.04
        cy = Wy.copy()
        cy[:3, 3] += tc - c_now
        zf_y = cy[:3, 2]
        a_y = max((TIP, -TIP), key=lambda a: float(np.dot(axis_angle_to_matrix(zf_y, a) @ (Rz @ cupax), out_y)))
        Ra = axis_angle_to_matrix(zf_y, a_y)
        tipped = make_transform(Ra @ cy[:3, :3], tc + Ra @ (cy[:3, 3] - tc))
        e = ex.reach_error(side, cy) + ex.reach_error(side, tipped) + 0.002 * abs(yaw)
        if best is None or e < best[0]:
            best = (e, cy, out_y)
        if yaw == 0.0 and e < 0.01:
            break
    _, carry, out = best
    yield from ex.move(side, carry, scale=0.6)
    zf = ex.robot_wrist(side)[:3, 2]
    cupax = ex.rot(cup)[:, 2]
    ang = max((TIP, -TIP), key=lambda a: float(np.dot(axis_angle_to_matrix(zf, a) @ cupax, out)))
    centre = ex.pos(cup) + ex.rot(cup)[:, 2] * 0.042
    yield from rotate_about(ex, side, centre, zf, ang, steps=14, step_time=0.12)
    yield from ex.wait(1.0)
    yield from rotate_about(ex, side, centre, zf, -ang, steps=10, step_time=0.12)
    yield from hold(ex, 2.0)


# ============================================================================ Bimanual
def handover(ex: Expert) -> Script:
    """Lift with the giving hand (its comfortable top grasp), bring it to the middle, take it
    palm-up from below with the receiving hand, its fingers across the giver's (so the two grips
    squeeze different faces), then let go with the giver.

    A top grasp with the giver's fingers pointing at the receiver's side looks tidy but is out of
    the arm's reach for most objects on its side of the table (measured: 10-20 cm IK error)."""
    roles = ex.info["roles"]
    obj, giver, recv = roles["target"], roles["giver"], roles["receiver"]
    hh = half_height(ex, obj)
    sgn = -1.0 if giver == "left" else 1.0  # toward the receiver's side
    for _ in range(3):
        if ex.time_left() < 8.0:
            return
        z0 = float(ex.pos(obj)[2])
        if (yield from grasp(ex, giver, obj, lift=0.12, attempts=1)):
            break
    else:
        return
    meet = np.array([ex.uniform(0.46, 0.5), sgn * -0.02, z0 + 0.17])
    for _ in range(2):
        W = ex.robot_wrist(giver)
        carry = W.copy()
        carry[:3, 3] += meet - ex.pos(obj)
        slipped = ex.dropped(giver, obj)
        if not (yield from ex.move(giver, carry, scale=0.6, abort=slipped)):
            return
        yield from ex.wait(0.3)
        # receiver: palm up under the object, fingers across the giver's fingers
        c = ex.pos(obj)
        zg = ex.robot_wrist(giver)[:3, 2]
        hg = np.array([zg[0], zg[1], 0.0])
        hg = hg / max(float(np.linalg.norm(hg)), 1e-6)
        across = np.array([-hg[1], hg[0], 0.0])
        if float(across[1]) * sgn < 0:  # first try the fingers out toward the receiver's own side
            across = -across
        dirs = []
        for base in (across, -across):
            for yaw in (0.0, 0.3, -0.3):
                dirs.append(axis_angle_to_matrix([0.0, 0.0, 1.0], yaw) @ base)
        for yaw in (0.0, -sgn * 0.4, sgn * 0.4):  # fingers forward (the old way)
            dirs.append(axis_angle_to_matrix([0.0, 0.0, 1.0], yaw) @ np.array([1.0, 0.0, 0.0]))
        cands = []
        for f in dirs:
            R = hand_frame(f, [0.0, 0.0, -1.0])
            p = c - R @ np.asarray(rm.grasp_point(hh))
            cands.append(ex.flange_to_wrist(make_transform(R, p)))
        Gr = ex.most_reachable(recv, cands)
        below = Gr.copy()
        below[2, 3] -= 0.08
        yield from ex.move(recv, below, hand=PREGRASP)
        yield from ex.move(recv, Gr, scale=0.4)
        yield from ex.hand_to(recv, CLOSED)
        yield from ex.wait(0.2)
        yield from release(ex, giver, 0.08)
        yield from ex.wait(0.3)
        if recv in ex.touching(obj) and giver not in ex.touching(obj) and ex.pos(obj)[2] > z0 + 0.06:
            yield from hold(ex, 2.0)
            return
        return


def lift_box(ex: Expert) -> Script:
    """Flat hands on the box's two ends, squeeze, lift together."""
    g = ex.refresh()["goal"]
    half = [float(v) for v in g["half"]]
    c = ex.pos("box")
    Rb = ex.rot("box")
    yb = Rb[:, 1] if Rb[1, 1] >= 0 else -Rb[:, 1]  # the box's long axis, pointing left
    targets = {}
    for side, s in (("left", 1.0), ("right", -1.0)):
        n = s * yb  # outward normal of this hand's face
        face = c + n * half[1]
        mid = tip_offset(ex, side, OPEN, 2)
        cands = []
        for f in (np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, -0.6]), Rb[:, 0]):
            f = f - np.dot(f, n) * n
            f /= np.linalg.norm(f)
            R = hand_frame(f, n)  # palm toward the box
            contact = face + n * (0.0095 + 0.004) + [0.0, 0.0, -0.01]
            cands.append(make_transform(R, contact - R @ (0.6 * mid)))
        targets[side] = (ex.most_reachable(side, cands), n)
    away = {s: T.copy() for s, (T, n) in targets.items()}
    for s, (T, n) in targets.items():
        away[s][:3, 3] += n * 0.06 + [0.0, 0.0, 0.04]
    yield from ex.together(ex.move("left", away["left"], hand=OPEN), ex.move("right", away["right"], hand=OPEN))
    yield from ex.hesitate()
    touch = {s: T.copy() for s, (T, n) in targets.items()}
    yield from ex.together(ex.move("left", touch["left"], scale=0.5), ex.move("right", touch["right"], scale=0.5))
    squeeze = {s: T.copy() for s, (T, n) in targets.items()}
    for s, (T, n) in targets.items():
        squeeze[s][:3, 3] -= n * 0.03
    yield from ex.together(ex.move("left", squeeze["left"], duration=0.5), ex.move("right", squeeze["right"], duration=0.5))
    yield from ex.wait(0.2)
    lift = {s: T.copy() for s, T in squeeze.items()}
    for s in lift:
        lift[s][2, 3] += 0.1
    yield from ex.together(ex.move("left", lift["left"], duration=1.2), ex.move("right", lift["right"], duration=1.2))
    yield from hold(ex, 2.0)


# ============================================================================ Contact-rich
def wipe_stain(ex: Expert) -> Script:
    """Slide the sponge flat over the stain with the flat of the fingers behind it, then over what
    is left of it.

    The sponge (9 x 6 cm) covers most of the 10 x 7.5 cm stain at once and wipes wherever it slides
    on the table; held in a pinch it slips while pressing (measured: 4/50), pushed it stays flat."""
    side = task_side(ex, "sponge")
    yield from park(ex, other(side))

    def left() -> list[np.ndarray]:
        return [np.asarray(c, dtype=np.float64) for c in ex.refresh()["goal"]["dirty_cells"]]

    def done() -> bool:
        g = ex.refresh()["goal"]
        return g["clean_fraction"] >= g["needed"] or ex.time_left() < 3.0

    centre = np.asarray(ex.refresh()["goal"]["stain_center"], dtype=np.float64)[:2]
    yield from push_object(ex, side, "sponge", lambda: centre, tries=3, tol=0.012, done=done)
    for _ in range(4):
        if done():
            break
        cells = left()
        if not cells:
            break
        # over the cells still dirty: past their middle, so the sponge's edge sweeps them
        here = ex.pos("sponge")[:2]
        mid = np.mean([c[:2] for c in cells], axis=0)
        d = mid - here
        n = float(np.linalg.norm(d))
        target = mid + (d / n * 0.015 if n > 1e-6 else 0.0)
        yield from push_object(ex, side, "sponge", lambda t=target: t, tries=1, tol=0.008, done=done)
    yield from hold(ex, 1.0)


def insert_peg(ex: Expert) -> Script:
    """Grasp the peg high, carry it over the hole turned onto the hole's faces, lower it in as it
    hangs in the hand (bottom face centred over the hole), let go.

    The peg is held in the ``WRAP`` (fingers 1.1 rad), not the full CLOSED wrap: fully curled, the
    pads press the peg's lower half back toward the wrist against the thumb and the palm on its top
    corner, and it kept turning in the hand (grasped palm level and held still after the lift, its
    tilt grew 8-18 deg in 2.5 s with CLOSED, 0-4 deg with the WRAP; seeds 0-5, measured). Either grasp holds the peg like a
    stiff pivot: turning the hand turns the peg about half as much (seed 45: the fingers 14 deg
    further up, the peg 7 deg straighter), so squaring the last 5-10 deg of lean took the fingers
    17-35 deg upward, which stretched the arm straight (elbow at 2-8 deg, seeds 0, 11, 30) or put the
    forearm on the table keep-off (seeds 30, 45) a few cm above the hole. The carry turns the peg
    upright once (19-25 deg of lean after the lift, 0-13 deg left); the rest is left to the hole: its 4 mm
    clearance takes a peg leaning that much, and the walls straighten it in the compliant grasp."""
    holder = ex.info["roles"]["receptacle"]
    side = task_side(ex, "peg")
    yield from park(ex, other(side))
    g = ex.refresh()["goal"]
    ph = float(ex.obj("peg")["size"][2])
    for _ in range(3):
        if ex.time_left() < 6.0:
            return
        if not (yield from grasp(ex, side, "peg", lift=0.14, hand=WRAP, depth=-0.6 * ph, attempts=1)):
            yield from ex.move_by(side, (0.0, 0.0, 0.03))
            continue
        hole = np.asarray(g["hole_center"], dtype=np.float64)  # top centre of the hole
        Rh = quat_to_matrix(np.asarray(g["hole_quat"], dtype=np.float64))
        Rp = ex.rot("peg")
        # the peg's most vertical axis up, its faces turned onto the hole's (a quarter turn is alike)
        R_off = ex.held_offset(side, "peg")[:3, :3]
        k = int(np.argmax(np.abs(Rp[2])))
        top = hole + [0.0, 0.0, ph + 0.025]
        off = ex.held_offset(side, "peg")
        best, err = None, np.inf
        # of the peg orientations that fit the square hole, the one the arm can hold over it (the
        # smallest turn from how the peg sits now is out of reach for some holders, measured)
        for quarter in range(4):
            for flip in (1.0, -1.0):
                Rt = Rh @ axis_angle_to_matrix([0.0, 0.0, 1.0], quarter * np.pi / 2)
                cand = _peg_target(Rt, k, flip)
                e = float(np.arccos(np.clip((np.trace(cand.T @ Rp) - 1) / 2, -1, 1)))
                Rw = cand @ off[:3, :3].T
                W = make_transform(Rw, top - Rw @ off[:3, 3])
                e = 0.05 * e + ex.reach_error(side, W)
                if e < err:
                    best, err = cand, e
        R_w = best @ R_off.T
        slipped = ex.dropped(side, "peg")
        if not (yield from ex.move(side, ex.wrist_for_object(side, "peg", top + [0.0, 0.0, 0.04], R_w), scale=0.6,
                                   abort=slipped)):
            continue
        # hold the peg as it hangs now (no further squaring, see above) and centre its bottom face
        # over the hole while watching it, then lower it in, still servoing
        R_peg = ex.rot("peg")
        k = int(np.argmax(np.abs(R_peg[2])))
        lean = R_peg[:, k] * np.sign(R_peg[2, k]) * ph  # bottom face centre -> peg centre
        lean[2] = 0.0
        yield from ex.servo_object(side, "peg", top + lean, R_peg, 1.2)
        # only the tip goes in under control (the curled fingertips must stay above the holder's
        # walls); released there, the peg slides down the 4 mm-clearance hole on its own
        depth_goal = hole[2] - 0.032 + ph
        for z in np.linspace(top[2], depth_goal, 8):
            yield from ex.servo_object(side, "peg", np.array([hole[0], hole[1], z]) + lean, R_peg, 0.25, gain=0.3)
        yield from ex.servo_object(side, "peg", np.array([hole[0], hole[1], depth_goal]) + lean, R_peg, 0.4, gain=0.3)
        yield from _let_go_of_peg(ex, side)
        yield from hold(ex, 1.5)
        return


def _let_go_of_peg(ex: Expert, side: str) -> Script:
    """Fingers open first, then the thumb swings back alongside the palm (``OPEN``); the peg slides
    down before the hand lifts away. The closing fingers push the peg ~2.5 cm nearer the wrist than
    the grasp aimed, so going back to the opposed pre-grasp thumb (the usual release) drove the thumb
    pad into the peg: it pressed the peg against the hole's wall (~3 -> 14 N), stalled (flex 1.26 of
    the commanded 0), and the lifting hand pulled the peg out again (seeds 5, 6, 12, 19, 29). Opening
    fingers and thumb at once, the thumb swinging back while the fingers still held the peg tipped a
    peg 2.5 cm in from 4 to ~30 deg, where it jammed (seeds 64, 87, 88; measured)."""
    q = ex.hand[side].copy()
    q[2:] = 0.0
    yield from ex.hand_to(side, q, 0.4)
    yield from ex.hand_to(side, OPEN, 0.4)
    yield from ex.wait(0.3)
    yield from ex.move_by(side, (0.0, 0.0, 0.1), scale=0.5)


def _peg_target(Rt: np.ndarray, k: int, flip: float) -> np.ndarray:
    """A peg orientation whose local axis ``k`` is vertical (sign ``flip``), faces along ``Rt``'s."""
    axes = [0, 1, 2]
    others = [a for a in axes if a != k]
    R = np.zeros((3, 3))
    R[:, k] = Rt[:, 2] * flip
    R[:, others[0]] = Rt[:, 0]
    R[:, others[1]] = np.cross(R[:, k], R[:, others[0]]) if (k, others[0]) in ((0, 1), (1, 2), (2, 0)) else \
        np.cross(R[:, others[0]], R[:, k])
    if np.linalg.det(R) < 0:
        R[:, others[1]] *= -1
    return R


SCRIPTS: dict[str, Callable[[Expert], Script]] = {
    "pick_up_object": pick_up_object,
    "place_on_plate": place_on_plate,
    "place_in_bowl": place_in_bowl,
    "ball_in_bucket": ball_in_bucket,
    "stack_cubes": stack_cubes,
    "pack_two_objects": pack_two_objects,
    "push_to_target": push_to_target,
    "press_button": press_button,
    "close_laptop": close_laptop,
    "open_drawer": open_drawer,
    "upright_bottle": upright_bottle,
    "pour_into_bowl": pour_into_bowl,
    "handover": handover,
    "lift_box": lift_box,
    "wipe_stain": wipe_stain,
    "insert_peg": insert_peg,
}
