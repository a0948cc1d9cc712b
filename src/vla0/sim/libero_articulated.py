"""The scripted LIBERO expert's primitives for articulated goals (``vla0.sim.libero_expert`` uses them).

    Drawer(scene, region, "open" | "close")    a cabinet drawer (a slide joint) pulled by its handle, or
                                               pushed shut by the closed fingertips
    Knob(scene, fixture, "turnon" | "turnoff") the stove's knob (a hinge) grasped and turned by the wrist

Each reads the joint the BDDL predicate is checked on (the region site's ``joints``, or the fixture's),
which end of the joint's range the predicate holds at (the fixture's own ``is_open`` / ``is_close`` /
``turn_on`` / ``turn_off``), and the moving body's collision geometry; it is done when LIBERO's
predicate holds (``object_states_dict[name]``) and the gripper has backed off. ``step`` returns
(eef target position, eef target rotation [3x3], gripper command), as ``PickPlace.step`` does with
a yaw.
"""

from __future__ import annotations

import numpy as np

OPEN, CLOSE = -1.0, 1.0
FINGER_REACH = 0.013  # the fingertips this far beyond the grip site along the approach axis
SPEED = {"pre": 1.0, "reach": 0.4, "pull": 0.5, "push": 0.5, "turn": 0.3, "back": 0.6, "up": 1.0}


def _body_boxes(scene, body: int) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(geom, world lo, world hi) of the body's collision geoms."""
    m, d = scene.model, scene.data
    out = []
    for g in range(m.ngeom):
        if m.geom_bodyid[g] != body or m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0:
            continue
        rg = d.geom_xmat[g].reshape(3, 3)
        c = d.geom_xpos[g] + rg @ m.geom_aabb[g][:3]
        h = np.abs(rg) @ m.geom_aabb[g][3:]
        out.append((g, c - h, c + h))
    return out


def _frame(approach: np.ndarray, closing: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """The grip site's rotation with its z along ``approach`` and the fingers closing along
    ``closing`` (the sign of the two that is nearer to ``rot``: the gripper is symmetric)."""
    best = None
    for sign in (1.0, -1.0):
        x = sign * closing
        m = np.column_stack([x, np.cross(approach, x), approach])
        angle = np.arccos(np.clip((np.trace(m @ rot.T) - 1.0) / 2.0, -1.0, 1.0))
        if best is None or angle < best[0]:
            best = (angle, m)
    return best[1]


class _Joint:
    """The LIBERO joint a predicate is checked on: its body, world axis and anchor, range, value."""

    def __init__(self, scene, name: str):
        m = scene.model
        self.scene, self.id = scene, m.joint(name).id
        self.qadr, self.body = m.jnt_qposadr[self.id], m.jnt_bodyid[self.id]
        self.type, self.range = int(m.jnt_type[self.id]), m.jnt_range[self.id].copy()

    @property
    def q(self) -> float:
        return float(self.scene.data.qpos[self.qadr])

    @property
    def axis(self) -> np.ndarray:
        return self.scene.data.xaxis[self.id].copy()

    @property
    def anchor(self) -> np.ndarray:
        return self.scene.data.xanchor[self.id].copy()


def _joints(scene, name: str) -> tuple[list[_Joint], object, str]:
    """The joints of a region site (``open wooden_cabinet_1_top_region``) or a fixture, the fixture
    (LIBERO's object, with the range checks) and its name."""
    env = scene.env
    if name in env.object_sites_dict and name not in env.obj_body_id:
        site = env.object_sites_dict[name]
        return [_Joint(scene, j) for j in site.joints], env.get_object(site.parent_name), site.parent_name
    fixture = env.get_object(name)
    return [_Joint(scene, j) for j in fixture.joints], fixture, name


class _Primitive:
    def __init__(self, scene, name: str, goal: str):
        self.scene, self.name, self.goal = scene, name, goal
        self.phase, self.count, self.done, self.plan = "pre", 0, False, {}

    def holds(self) -> bool:
        """LIBERO's own check of the predicate, now."""
        state = self.scene.env.object_states_dict[self.name]
        check = {"open": "is_open", "close": "is_close", "turnon": "turn_on", "turnoff": "turn_off"}[self.goal]
        return bool(getattr(state, check)())

    def _next(self, phase: str) -> None:
        self.phase, self.count = phase, 0

    def _retreat(self, eef, away: np.ndarray, frame, grip, height: float = 0.0):
        """Back off along ``away`` (horizontal), then up 8 cm, at least to ``height``; done after."""
        if self.phase == "back":
            if "from" not in self.plan:
                self.plan["from"] = eef.copy()
            goal = self.plan["from"] + away * 0.08
            if np.linalg.norm(goal - eef) < 0.01 or self.count > 30:
                self._next("up")
                self.plan["top"] = np.array([eef[0], eef[1], max(eef[2] + 0.08, height)])
            return goal, frame, grip
        if np.linalg.norm(self.plan["top"] - eef) < 0.02 or self.count > 40:
            self.done = True
        return self.plan["top"], frame, grip


class Drawer(_Primitive):
    """``open``: grasp the drawer's handle from the front (the gripper pointing into the cabinet, the
    fingers closing vertically), pull it along the slide axis to the open end, release, back off.
    ``close``: the closed fingertips against the handle's front (fingers closing horizontally), push
    to the closed end, back off."""

    def __init__(self, scene, region: str, goal: str):
        super().__init__(scene, region, goal)
        joints, fixture, self.fixture = _joints(scene, region)
        slides = [j for j in joints if j.type == 2]
        if not slides:
            raise ValueError(f"{region} has no slide joint: no drawer primitive for it")
        self.joint = slides[0]
        check = fixture.is_open if goal == "open" else fixture.is_close
        lo, hi = self.joint.range
        self.end = lo if check(lo) else hi  # the end of the range the predicate holds at

    def _handle(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centre, lo, hi) of the drawer's handle: its collision geom that stands out furthest along
        the opening direction."""
        d = self.out
        boxes = _body_boxes(self.scene, self.joint.body)
        _, lo, hi = max(boxes, key=lambda b: float((b[1] + b[2]) / 2 @ d + (b[2] - b[1]) / 2 @ np.abs(d)))
        return (lo + hi) / 2, lo, hi

    def step(self, eef, rot, gripper_qpos):
        self.count += 1
        if not self.plan:
            axis = self.joint.axis
            # the drawer moves by q * axis: towards its open end, the way the open end lies
            to_end = np.sign(self.end - self.joint.q) or 1.0
            d = axis * to_end if self.goal == "open" else -axis * to_end
            d[2] = 0.0
            self.out = d / np.linalg.norm(d)  # horizontal, out of the cabinet
            closing = np.array([0.0, 0.0, 1.0]) if self.goal == "open" else np.cross([0.0, 0.0, 1.0], self.out)
            self.plan["frame"] = _frame(-self.out, closing, rot)
        frame, out = self.plan["frame"], self.out
        centre, lo, hi = self._handle()
        front = centre @ out + (hi - lo) / 2 @ np.abs(out)  # the handle's face towards the gripper
        grip = OPEN if self.goal == "open" else CLOSE
        if self.goal == "open":  # the grip site at the handle's centre: the fingertips reach behind it
            contact = centre
        else:  # the fingertips on the handle's front
            contact = centre + out * (front - centre @ out + FINGER_REACH)
        if self.phase == "pre":  # in front of the handle, over the way there, turned
            pre = contact + out * 0.1
            high = max(eef[2], pre[2])
            goal = pre if np.linalg.norm(pre[:2] - eef[:2]) < 0.03 else np.array([pre[0], pre[1], high])
            err = np.arccos(np.clip((np.trace(frame @ rot.T) - 1.0) / 2.0, -1.0, 1.0))
            if (np.linalg.norm(pre - eef) < 0.01 and err < 0.08) or self.count > 120:
                self._next("reach" if self.goal == "open" else "push")
            return goal, frame, grip
        if self.phase == "reach":
            if np.linalg.norm(contact - eef) < 0.006 or self.count > 50:
                self._next("close")
            return contact, frame, OPEN
        if self.phase == "close":
            width = float(np.sum(np.abs(gripper_qpos)))
            still = abs(width - self.plan.get("width", np.inf)) < 2e-4
            self.plan["width"] = width
            if (self.count > 4 and still) or self.count > 30:
                self._next("pull")
            return contact, frame, CLOSE
        if self.phase in ("pull", "push"):
            remaining = abs(self.end - self.joint.q)
            goal = contact + (out if self.goal == "open" else -out) * (remaining + 0.03)
            held = self.holds() and remaining < 0.012
            self.plan["held"] = self.plan.get("held", 0) + 1 if held else 0
            if self.plan["held"] >= 3 or self.count > 120:
                self._next("release" if self.goal == "open" else "back")
            return goal, frame, CLOSE
        if self.phase == "release":
            if self.count > 8:
                self._next("back")
            return eef, frame, OPEN
        return self._retreat(eef, out, frame, grip, self.scene.box(self.fixture)["hi"][2] + 0.06)


class Knob(_Primitive):
    """``turnon`` / ``turnoff``: grasp the knob's grip from above at its hinge (the fingers closing
    across it), turn the wrist about the hinge until the knob is past LIBERO's threshold, release,
    lift."""

    LEAD = 0.3  # rad ahead of the knob the wrist aims
    MARGIN = 0.25  # rad past the predicate's threshold

    def __init__(self, scene, fixture: str, goal: str):
        super().__init__(scene, fixture, goal)
        joints, obj, _ = _joints(scene, fixture)
        hinges = [j for j in joints if j.type == 3]
        if not hinges:
            raise ValueError(f"{fixture} has no hinge joint: no knob primitive for it")
        self.joint = hinges[0]
        check = obj.turn_on if goal == "turnon" else obj.turn_off
        lo, hi = self.joint.range
        self.end = hi if check(hi) else lo
        grid = np.linspace(lo, hi, 200)  # where the predicate starts to hold, coming from the other end
        held = [q for q in grid if check(q)]
        self.threshold = min(held) if self.end == hi else max(held)

    def _plan(self, rot) -> None:
        d, body = self.scene.data, self.joint.body
        boxes = _body_boxes(self.scene, body)
        floor = min(b[2][2] for b in boxes)  # the knob's base plate (the lowest top)
        arms = [b for b in boxes if b[2][2] > floor + 0.01]  # what rises above it: the knob's grip
        lo = np.min([b[1] for b in arms], axis=0)
        hi = np.max([b[2] for b in arms], axis=0)
        anchor, z = self.joint.anchor, self.joint.axis
        rb = d.xmat[body].reshape(3, 3)
        corners = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
        local = corners @ rb[:2, :2]  # the grip's corners along the knob's own horizontal axes
        k = int(np.argmax(np.ptp(local, axis=0)))  # its long axis
        across = np.array([rb[0, 1 - k], rb[1, 1 - k], 0.0])
        centre = np.clip(anchor[:2], lo[:2], hi[:2])  # at the hinge, where the hinge runs through the grip
        height = max(floor + FINGER_REACH + 0.005, hi[2] - 0.015)
        self.plan = {"grasp": np.array([centre[0], centre[1], height]), "q0": self.joint.q,
                     "sign": float(np.sign(self.end - self.joint.q) or 1.0) * float(np.sign(z[2]) or 1.0),
                     "frame": _frame(np.array([0.0, 0.0, -1.0]), across, rot)}  # fmt: skip

    def step(self, eef, rot, gripper_qpos):
        self.count += 1
        if not self.plan:
            self._plan(rot)
        plan = self.plan
        frame, grasp = plan["frame"], plan["grasp"]
        if self.phase == "pre":  # over the grip, turned across it, open
            above = grasp + np.array([0.0, 0.0, 0.08])
            err = np.arccos(np.clip((np.trace(frame @ rot.T) - 1.0) / 2.0, -1.0, 1.0))
            if (np.linalg.norm(above - eef) < 0.01 and err < 0.08) or self.count > 80:
                self._next("reach")
            return above, frame, OPEN
        if self.phase == "reach":
            if np.linalg.norm(grasp - eef) < 0.005 or self.count > 50:
                self._next("close")
            return grasp, frame, OPEN
        if self.phase == "close":
            width = float(np.sum(np.abs(gripper_qpos)))
            still = abs(width - plan.get("width", np.inf)) < 2e-4
            plan["width"] = width
            if (self.count > 4 and still) or self.count > 30:
                self._next("turn")
            return grasp, frame, CLOSE
        turned = abs(self.joint.q - plan["q0"])
        if self.phase == "turn":
            needed = abs(self.threshold - plan["q0"]) + self.MARGIN
            spin = _rot_z(plan["sign"] * min(turned + self.LEAD, needed))
            past = abs(self.joint.q - plan["q0"]) >= needed - 0.01 and self.holds()
            moving = abs(self.joint.q - plan.get("last", np.inf)) > 1e-3
            plan["last"], plan["still"] = self.joint.q, 0 if moving else plan.get("still", 0) + 1
            stuck = plan["still"] >= 8 and self.holds()  # held, and turned as far as it goes
            if past or stuck or abs(self.joint.q - self.end) < 0.02 or self.count > 120:
                self._next("release")
            return grasp, spin @ frame, CLOSE
        spin = _rot_z(plan["sign"] * turned)
        if self.phase == "release":
            if self.count > 8:
                self._next("up")
            return grasp, spin @ frame, OPEN
        top = grasp + np.array([0.0, 0.0, 0.08])
        if np.linalg.norm(top - eef) < 0.02 or self.count > 25:
            self.done = True
        return top, spin @ frame, OPEN


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
