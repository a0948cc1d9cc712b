"""Scripted LIBERO experts: waypoint controllers over the simulator's privileged state.

    expert = LiberoExpert(env)     # env: LIBERO's ControlEnv / OffScreenRenderEnv
    expert.reset()                 # after env.reset() (+ set_init_state) and the settle steps
    action = expert.act(raw_obs)   # [7]: OSC_POSE delta (position, axis-angle), gripper -1 open / +1 close

The expert reads the task's BDDL goal (``parsed_problem["goal_state"]``) and turns each predicate
into a primitive: ``on`` / ``in`` a pick-and-place (``PickPlace``); ``open`` / ``close`` of a
cabinet's drawer a grasp of its handle and a pull along the slide joint, or a push of the closed
fingertips (``libero_articulated.Drawer``); ``turnon`` / ``turnoff`` a grasp of the stove's knob at
its hinge and a turn of the wrist (``libero_articulated.Knob``). ``plan`` orders them: knobs, drawers
opened (also a closed drawer that an ``in`` puts something into), pick-and-places, drawers closed.
A primitive is a list of waypoints computed from the live MuJoCo state (bodies' poses, collision
geometry, sites, joints), followed by a proportional controller that writes LIBERO's own action:
robosuite's ``OSC_POSE`` with ``control_delta``, where 1 is 0.05 m of position or 0.5 rad of
rotation change of the controller's target per step (as in LIBERO's datasets, actions stay in
[-1, 1]). ``covered(goal)`` says which goals it has primitives for (not the microwave's door).

This module knows LIBERO's simulator, not vla0's models or datasets.
"""

from __future__ import annotations

import numpy as np

from vla0.sim.libero_articulated import SPEED as ARTICULATED_SPEED
from vla0.sim.libero_articulated import Drawer, Knob

POS_UNIT, ROT_UNIT = 0.05, 0.5  # metres / radians of target change per unit of action (osc_pose.json)
OPEN, CLOSE = -1.0, 1.0
# eef orientation pointing down, fingers closing along world y (the Panda's rest pose in LIBERO)
DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
MAX_GRIP_WIDTH = 0.075  # wider than this along both horizontal axes: grasped by its rim (bowls)
NO_TURN_WIDTH = 0.066  # an object at most this wide along the fingers' axis is grasped without turning
RIM_DEPTH = 0.015  # how far below a rim the fingers close
RIM_IN = 0.005  # the rim wall this far inside the outer edge
HAND_HALF = (0.1, 0.035)  # the hand's half extent along the fingers' closing axis / across it
DROP = 0.025  # the object's bottom this high above its target when released
SPEED = {"above": 1.0, "descend": 0.8, "lift": 1.0, "carry": 1.0, "lower": 0.5}  # action caps per phase
PRIMITIVES = ("on", "in", "open", "close", "turnon", "turnoff")
DRAWER_FIXTURES = ("cabinet",)  # open / close: the drawers of LIBERO's cabinets (slide joints), not doors


def covered(goal_state) -> bool:
    """True when every predicate of a BDDL goal has a primitive here (``open`` / ``close`` only of a
    cabinet's drawer region: the microwave's door is a hinge)."""
    def one(p) -> bool:
        name = p[0].lower()
        if name in ("open", "close"):
            return any(f in p[1] for f in DRAWER_FIXTURES) and p[1].endswith("_region")
        return name in PRIMITIVES

    return all(one(p) for p in goal_state)


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _axis_angle(m: np.ndarray) -> np.ndarray:
    """The rotation vector of a rotation matrix."""
    angle = np.arccos(np.clip((np.trace(m) - 1.0) / 2.0, -1.0, 1.0))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-9:  # angle near pi
        w, v = np.linalg.eigh((m + m.T) / 2.0)
        axis = v[:, np.argmax(w)]
        return axis * angle
    return axis / norm * angle


class Scene:
    """Read-only views of the simulation: a body's box in the world, a site's pose."""

    def __init__(self, env):
        self.env = env.env if hasattr(env, "env") and hasattr(env.env, "sim") else env
        self.model, self.data = self.env.sim.model._model, self.env.sim.data._data
        self._local: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def body_id(self, name: str) -> int:
        return self.env.obj_body_id[name]

    def _subtree(self, root: int) -> set[int]:
        m = self.model
        return {b for b in range(m.nbody) if b == root or _ancestor(m.body_parentid, b, root)}

    def local_box(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(centre, half sizes) of the body's collision geometry in its own frame."""
        if name not in self._local:
            m, d = self.model, self.data
            bid = self.body_id(name)
            bodies = self._subtree(bid)
            rb, pb = d.xmat[bid].reshape(3, 3), d.xpos[bid]
            lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
            for g in range(m.ngeom):
                if m.geom_bodyid[g] not in bodies or m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0:
                    continue
                rg = d.geom_xmat[g].reshape(3, 3)
                centre, half = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
                c = rb.T @ (d.geom_xpos[g] + rg @ centre - pb)
                h = np.abs(rb.T @ rg) @ half
                lo, hi = np.minimum(lo, c - h), np.maximum(hi, c + h)
            self._local[name] = ((lo + hi) / 2, (hi - lo) / 2)
        return self._local[name]

    def pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        bid = self.body_id(name)
        return self.data.xpos[bid].copy(), self.data.xmat[bid].reshape(3, 3).copy()

    def box(self, name: str) -> dict:
        """The body's box in the world: centre, lo, hi (axis-aligned), its horizontal axes with widths."""
        centre_l, half = self.local_box(name)
        p, r = self.pose(name)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half + centre_l
        world = corners @ r.T + p
        up = int(np.argmax(np.abs(r[2])))  # the body axis closest to world z
        axes = []
        for k in range(3):
            if k == up:
                continue
            direction = r[:2, k]
            n = np.linalg.norm(direction)
            axes.append((direction / n if n > 1e-6 else np.array([1.0, 0.0]), 2 * half[k]))
        return {"centre": r @ centre_l + p, "lo": world.min(0), "hi": world.max(0), "axes": axes}

    def is_site(self, name: str) -> bool:
        return name in self.env.object_sites_dict and name not in self.env.obj_body_id

    def site(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(position, half sizes) of a region site, its size turned into the world frame."""
        sid = self.model.site(name).id
        pos = self.data.site_xpos[sid].copy()
        mat = self.data.site_xmat[sid].reshape(3, 3)
        size = np.asarray(getattr(self.env.object_sites_dict[name], "size", self.model.site_size[sid]), float)
        return pos, np.abs(mat @ size)

    def site_parent(self, name: str) -> str | None:
        """The movable object or fixture a region site belongs to (None for the table's regions)."""
        parent = getattr(self.env.object_sites_dict[name], "parent_name", None)
        return parent if parent in self.env.obj_body_id else None

    def eef_rotation(self) -> np.ndarray:
        robot = self.env.robots[0]
        return self.data.site_xmat[robot.eef_site_id].reshape(3, 3).copy()

    def object_names(self) -> list[str]:
        return list(self.env.objects_dict)

    def blocked(self, name: str, centre: np.ndarray, axis: np.ndarray, half, above: float) -> bool:
        """True when collision geometry other than the robot's and ``name``'s rises above height
        ``above`` within the horizontal rectangle at ``centre``, half sizes ``half`` along ``axis`` and
        across it: no room for the hand there."""
        a = np.asarray(axis, float) / np.linalg.norm(axis)
        b = np.array([-a[1], a[0]])
        m, d = self.model, self.data
        own = self._subtree(self.body_id(name))
        if not hasattr(self, "_scenery"):  # collision geoms of everything but the robot and the world
            self._scenery = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0
                             and (m.geom_contype[g] or m.geom_conaffinity[g])
                             and not m.body(m.geom_bodyid[g]).name.startswith(("robot", "gripper", "mount"))]  # fmt: skip
        for g in self._scenery:
            if m.geom_bodyid[g] in own:
                continue
            rg = d.geom_xmat[g].reshape(3, 3)
            c = d.geom_xpos[g] + rg @ m.geom_aabb[g][:3]
            h = np.abs(rg) @ m.geom_aabb[g][3:]
            if c[2] + h[2] <= above:
                continue
            gap = c[:2] - centre  # separating axes: the world's x, y and the rectangle's own two
            if np.any(np.abs(gap) > h[:2] + np.abs(a) * half[0] + np.abs(b) * half[1]):
                continue
            if abs(gap @ a) > half[0] + np.abs(a) @ h[:2] or abs(gap @ b) > half[1] + np.abs(b) @ h[:2]:
                continue
            return True
        return False


def _yaw_of(axis: np.ndarray) -> float:
    """The turn about world z that makes the fingers close along ``axis`` (at most 90 degrees either
    way: the gripper is symmetric)."""
    yaw = np.arctan2(axis[1], axis[0]) - np.pi / 2
    return float((yaw + np.pi / 2) % np.pi - np.pi / 2)


def _unit(angle: float) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])


def _ancestor(parents, body: int, root: int) -> bool:
    while body != 0:
        body = parents[body]
        if body == root:
            return True
    return False


class PickPlace:
    """Grasp ``obj`` from above, carry it over ``target`` (a body or a region site), lower, release."""

    def __init__(self, scene: Scene, obj: str, target: str, relation: str):
        self.scene, self.obj, self.target, self.relation = scene, obj, target, relation
        self.phase, self.count, self.plan = "above", 0, None
        self.done = False
        self.transit = False  # after a drawer: over to the object at the height it starts at, then down

    def _grasp(self, eef: np.ndarray) -> tuple[np.ndarray, float]:
        """Grasp point (world) and the yaw of the closing axis for the object as it lies now."""
        box = self.scene.box(self.obj)
        (a0, w0), (a1, w1) = box["axes"]
        top, bottom = box["hi"][2], box["lo"][2]
        centre = box["centre"].copy()
        if min(w0, w1) <= MAX_GRIP_WIDTH:
            # no turn of the wrist where the object fits across the fingers as they are (cans, bottles):
            # closing along world y, else x, else across the object's narrow side
            across = lambda d: abs(a0 @ d) * w0 + abs(a1 @ d) * w1  # noqa: E731
            axis = next((d for d in (np.array([0.0, 1.0]), np.array([1.0, 0.0])) if across(d) <= NO_TURN_WIDTH),
                        a0 if w0 <= w1 else a1)  # fmt: skip
            height = top - bottom
            z = top - min(0.03, height / 2) if height > 0.06 else max(centre[2], bottom + 0.015)
            point = np.array([centre[0], centre[1], z])
        else:  # a bowl: its rim, on the side with most room, fingers closing across the rim
            radius = min(w0, w1) / 2
            sides = [(u, u) for u in (np.array([1.0, 0]), np.array([-1.0, 0]), np.array([0, 1.0]), np.array([0, -1.0]))]
            best, p, axis = self._rim(sides, centre, radius, top, eef)
            if best < -0.5:  # the hand meets something on every side (an open drawer over the bowl):
                # the diagonals too, and the fingers turned 45 degrees off the radius
                sides = [(_unit(a), _unit(a + da)) for a in np.arange(8) * np.pi / 4 for da in (0.0, np.pi / 4, -np.pi / 4)]
                best, p, axis = self._rim(sides, centre, radius, top, eef)
            point = np.array([p[0], p[1], top - RIM_DEPTH])
        return point, _yaw_of(axis)

    def _rim(self, sides, centre, radius, top, eef):
        """(score, point, closing axis) of the best rim grasp among (direction from the centre,
        closing axis) pairs: room up to 12 cm counts, then the near side, then no turn of the wrist;
        -1 where the hand (20 cm along the fingers, 7 across) would meet something above the rim."""
        best = (-np.inf, None, None)
        for u, closing in sides:
            p = centre[:2] + u * (radius - RIM_IN)
            room = min((np.linalg.norm(self.scene.box(o)["centre"][:2] - p) for o in self.scene.object_names()
                        if o != self.obj), default=1.0)  # fmt: skip
            score = min(room, 0.12) - 0.3 * np.linalg.norm(p - eef[:2]) - 0.03 * abs(_yaw_of(closing))
            score -= 1.0 * self.scene.blocked(self.obj, p, closing, HAND_HALF, top - RIM_DEPTH + 0.015)
            if score > best[0]:
                best = (score, p, closing)
        return best

    def _target(self) -> tuple[np.ndarray, float, float]:
        """(x, y) of where the object's centre goes, the height its bottom is released at, and the
        top of what it goes on or into (to carry it over)."""
        if self.scene.is_site(self.target):
            pos, half = self.scene.site(self.target)
            parent = self.scene.site_parent(self.target)
            if self.relation == "in" and parent is not None:  # a container: dropped in over its rim
                top = self.scene.box(parent)["hi"][2]
                return pos[:2], top + 0.01, top
            top = pos[2] + half[2] if self.relation == "on" else pos[2] - half[2]
            return pos[:2], top, top
        box = self.scene.box(self.target)
        return box["centre"][:2], box["hi"][2], box["hi"][2]

    def step(self, eef: np.ndarray, rot: np.ndarray, gripper_qpos: np.ndarray):
        """(target position, target yaw, gripper command) for this step."""
        if self.plan is None:
            point, yaw = self._grasp(eef)
            self.plan = {"grasp": point, "yaw": yaw, "start_z": eef[2]}
        plan, self.count = self.plan, self.count + 1
        grasp, yaw = plan["grasp"], plan["yaw"]
        obj_box = self.scene.box(self.obj)
        clear = 0.1
        if self.phase == "above":
            goal = np.array([grasp[0], grasp[1], grasp[2] + clear])
            if self.transit and np.linalg.norm(goal[:2] - eef[:2]) > 0.02:
                goal[2] = max(goal[2], plan["start_z"])
            if np.linalg.norm(goal - eef) < 0.01 or self.count > 60:
                self._next("descend")
            return goal, yaw, OPEN
        if self.phase == "descend":
            if np.linalg.norm(grasp - eef) < 0.006 or self.count > 40:
                self._next("close")
            return grasp, yaw, OPEN
        if self.phase == "close":
            width = float(np.sum(np.abs(gripper_qpos)))
            still = abs(width - plan.get("width", np.inf)) < 2e-4
            plan["width"] = width
            if (self.count > 4 and still) or self.count > 50:
                self._next("lift")
                plan["offset"] = obj_box["centre"][:2] - eef[:2]  # object centre relative to the fingers
                plan["hang"] = eef[2] - obj_box["lo"][2]
            return grasp, yaw, CLOSE
        xy, release, over = self._target()
        carry_z = max(max(release, over) + plan["hang"] + 0.05, grasp[2] + 0.08)
        if self.phase in ("carry", "lower"):  # the object hangs from the fingers: aim its centre, as it is now
            plan["offset"] = obj_box["centre"][:2] - eef[:2]
            plan["hang"] = eef[2] - obj_box["lo"][2]
        place = xy - plan["offset"]
        if self.phase == "lift":
            goal = np.array([eef[0], eef[1], carry_z])
            if abs(goal[2] - eef[2]) < 0.02 or self.count > 40:
                self._next("carry")
            return goal, yaw, CLOSE
        if self.phase == "carry":
            goal = np.array([place[0], place[1], carry_z])
            if np.linalg.norm(goal[:2] - eef[:2]) < 0.008 or self.count > 80:
                self._next("lower")
            return goal, yaw, CLOSE
        if self.phase == "lower":
            goal = np.array([place[0], place[1], release + plan["hang"] + DROP])
            if obj_box["lo"][2] < release + DROP + 0.005 or abs(goal[2] - eef[2]) < 0.005 or self.count > 60:
                self._next("release")
                plan["hold"] = goal
            return goal, yaw, CLOSE
        if self.phase == "release":
            if self.count > 8:
                self._next("retreat")
            return plan["hold"], yaw, OPEN
        goal = np.array([eef[0], eef[1], carry_z])
        if self.count > 15:
            self.done = True
        return goal, yaw, OPEN

    def _next(self, phase: str) -> None:
        self.phase, self.count = phase, 0


def plan(scene: Scene, goal_state) -> list:
    """The primitives of a BDDL goal, in an order that can reach it: knobs first, then drawers opened
    (also a closed drawer that an ``in`` puts something into), then the pick-and-places in the
    goal's order, then drawers closed."""
    first, opens, places, closes = [], [], [], []
    for p in goal_state:
        name = p[0].lower()
        if name in ("turnon", "turnoff"):
            first.append(Knob(scene, p[1], name))
        elif name == "open":
            opens.append(Drawer(scene, p[1], "open"))
        elif name == "close":
            closes.append(Drawer(scene, p[1], "close"))
        else:
            if name == "in" and _is_drawer(scene, p[2]) and p[2] not in {d.name for d in opens}:
                drawer = Drawer(scene, p[2], "open")
                if not drawer.holds():
                    opens.append(drawer)
            places.append(PickPlace(scene, p[1], p[2], name))
    for place in places:
        place.transit = bool(opens)
    return first + opens + places + closes


def _is_drawer(scene: Scene, region: str) -> bool:
    site = scene.env.object_sites_dict.get(region)
    return scene.is_site(region) and bool(getattr(site, "joints", None)) and any(f in region for f in DRAWER_FIXTURES)


class LiberoExpert:
    """The scripted expert of one LIBERO task (its env's BDDL goal)."""

    def __init__(self, env, gain: float = 2.0):
        self.env, self.gain = env, gain
        self.scene = Scene(env)
        self.reset()

    def reset(self) -> None:
        self.scene = Scene(self.env)
        goal = self.scene.env.parsed_problem["goal_state"]
        if not covered(goal):
            raise ValueError(f"no scripted expert for the goal {goal}")
        self.primitives = plan(self.scene, goal)

    def act(self, raw: dict) -> np.ndarray:
        """The action for LIBERO's raw observation (``robot0_eef_pos``, ``robot0_gripper_qpos``)."""
        return self.step(raw["robot0_eef_pos"], raw["robot0_gripper_qpos"])

    def step(self, eef_pos, gripper_qpos) -> np.ndarray:  # [7]
        eef = np.asarray(eef_pos, float)
        rot = self.scene.eef_rotation()  # the grip site's (the controller's frame; robot0_eef_quat is the hand's)
        while len(self.primitives) > 1 and self.primitives[0].done:
            self.primitives.pop(0)
        prim = self.primitives[0]
        goal, yaw, grip = prim.step(eef, rot, np.asarray(gripper_qpos, float))  # yaw: a float, or a rotation
        speeds = ARTICULATED_SPEED if isinstance(prim, (Drawer, Knob)) else SPEED
        cap = speeds.get(getattr(prim, "phase", ""), 1.0)
        pos = np.clip((goal - eef) / POS_UNIT * self.gain, -cap, cap)
        target = _rot_z(yaw) @ DOWN if np.ndim(yaw) == 0 else yaw
        turn = _axis_angle(target @ rot.T)
        ang = np.clip(turn / ROT_UNIT, -1.0, 1.0)
        return np.concatenate([pos, ang, [grip]])
