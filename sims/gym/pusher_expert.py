"""Pusher-v5's scripted expert. The scripted expert (``PusherExpert``) reads the object and goal positions. Pusher's
hand is a fork: a bar across the wrist and two prongs forward, the only parts that
touch the object. The expert puts the object in the corner between the bar and one
prong, turned 45° so that the two walls push it along the line to the goal (a single
wall, frictionless as every contact here is, lets the object slide off it), and pushes
it there a fixed depth into the contact. Depth matters: the object is nearly massless
and its contacts are soft, so it moves at a speed set by how far the fork presses into
it (about 6–8 cm/s at 3.5 cm), and a fork pushed faster passes through it. What sets the
speed is how many contact points MuJoCo finds between the fork and the object: each
carries about 0.01 N against the object's slide damping (0.5 N s/m), and a deeper press
finds fewer. A push that starts from the approach runs with the fork lagging its target,
about 2.6 cm deep, six points and up to 10 cm/s; a push that restarts against a moved
object settles 3.2 cm deep, with two points, at 4 cm/s. So after a jump the fork presses
less deep while the object is slower than ``SPEED_WANT``.

A push can run into the arm's reach: when the object is moved (or the line to the goal
turns), the corner in use may need a pose past the joint ranges, and the fork, held at the
nearest pose it reaches, rides up over the object and stalls. The expert then comes at the
object again: it lifts the fork, swings over to the corner (or IK branch) that does reach,
and comes down beside the object as at the start.
"""

from __future__ import annotations

import mujoco
import numpy as np

from controllers import Arm

FORK_BODY = "r_wrist_roll_link"  # carries the bar (along its y axis) and the prongs (along x)
PUSH_DEPTH = 0.035  # [m] how far the fork presses into the object while pushing
APPROACH_GAP = 0.01  # [m] clearance to the object while the fork comes down beside it
LIFT = 0.12  # [m] the fork comes down from this far above its pushing pose
TRANSIT_FRAMES, DESCEND_FRAMES = 8, 5  # frames to swing over the object, to come down
HOLD_RADIUS = 0.03  # [m] the fork stops pressing once the object is this close to the goal
MAX_TILT = 0.5  # [rad] pitch and roll of the fork allowed before the IK is penalised
CORNERS = (1, -1)  # which prong (local y = ±offset) the object sits against
REACH_COST = 1e-3  # IK cost (½ Σ residual²) past which the pushing pose counts as out of reach
SWITCH_RATIO = 0.1  # a new approach is taken only if its IK cost is below this share of the old one
LIFT_FRAMES = 3  # frames to lift the fork clear of the object before swinging to a new pose
JUMP = 0.02  # [m] the object or the goal moved this far in one frame: it was moved, not pushed
PATH_POINTS = 5  # pushing poses checked along the rest of a push
SPEED_WANT, SPEED_FRAMES = 0.06, 3  # [m/s] object speed toward the goal wanted, over frames
DEPTH_GAIN, DEPTH_LESS = 0.3, 0.008  # [m per m/s] less depth per speed missing, [m] at most
STALL_FRAMES, STALL_GAIN = 10, 0.01  # a push stalls: under STALL_GAIN [m] nearer the goal in that many frames


def _turn(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


class PusherExpert:
    """Pushes the object to the goal with the corner of the fork; joint targets by IK.

    Phases: swing (joint-space interpolation, 0.4 s) to a pose ``LIFT`` above the pushing
    pose, come down beside the object, then push: every frame the fork is posed so that
    the object sits in its corner ``PUSH_DEPTH`` deep, the corner's bisector along the
    line from the object to the goal; within ``HOLD_RADIUS`` of the goal it only touches.
    The pose is solved by bounded least squares on the joint positions (position of the
    fork, the yaw of its prongs; pitch and roll up to ``MAX_TILT`` are free), warm-started
    from the last solution so that the arm stays on one IK branch; at reset the corner
    (of the two) whose pose the arm reaches best is chosen from a few random starts.
    While pushing, once the pose is out of reach (IK cost over ``REACH_COST``) and another
    corner or IK branch reaches it, the fork lifts ``LIFT`` and comes at the object again.
    ``approaches`` counts the approaches of the episode (1 without a recovery). Once the
    object or goal has jumped, the press eases by ``DEPTH_GAIN`` per m/s the object moves
    under ``SPEED_WANT`` (at most ``DEPTH_LESS``)."""

    def __init__(self, model: mujoco.MjModel, arm: Arm, frame_s: float = 0.05) -> None:
        self.model = model
        self.frame_s = frame_s  # [s] between two calls of ``act``
        self.data = mujoco.MjData(model)  # scratch data for forward kinematics
        self.body = model.body(FORK_BODY).id
        self.qpos_idx = arm.qpos_idx
        self.lo, self.hi = arm.q_min + 0.02, arm.q_max - 0.02
        fork = [g for g in range(model.ngeom) if model.geom_bodyid[g] == self.body and model.geom_contype[g]]
        self.bar_radius = float(model.geom_size[fork[0], 0])
        self.prong_offset = float(max(abs(model.geom_pos[g, 1]) for g in fork))
        obj = next(g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body("object").id)
        self.object_radius = float(model.geom_size[obj, 0])
        self.rng = np.random.default_rng(0)  # restarts of the IK; reseeded by every reset
        self.reset_state(np.zeros(7), 0)

    def reset_state(self, q: np.ndarray, corner: int) -> None:
        self.q_start, self.q, self.q_above = q.copy(), q.copy(), q.copy()
        self.corner, self.phase, self.k, self.ik_cost = corner, "swing", 0, 0.0
        self.approaches = 1
        self.jumped = False  # the object or the goal was moved in this episode
        self.check_reach = False  # moved since the push last checked its reach
        self.seen: np.ndarray | None = None  # object and goal xy at the last frame
        self.to_goal: list[float] = []  # object to goal over the frames of this push [m]
        self.lift_xy = np.zeros(2)  # [m] where the fork lifts from when it comes at the object again

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position and rotation matrix of the fork at joint positions ``q``."""
        self.data.qpos[self.qpos_idx] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.xpos[self.body].copy(), self.data.xmat[self.body].reshape(3, 3).copy()

    def _residual(self, q: np.ndarray, xy: np.ndarray, axis: np.ndarray, height: float, lift: float) -> np.ndarray:
        x, rot = self.forward(q)
        # The bar at the object's mid-height, lower when the prongs tilt up and higher when
        # they tilt down, so that neither the prong tips reach the table nor the bar rides over.
        z = height + float(np.clip(-0.05 * rot[2, 0], -0.02, 0.02)) + lift
        prongs = rot[:, 0]
        return np.concatenate([
            10.0 * (x - [xy[0], xy[1], z]),
            [3.0 * (prongs[0] * axis[1] - prongs[1] * axis[0]), 3.0 * min(0.0, prongs[:2] @ axis)],
            [3.0 * max(0.0, abs(rot[2, 0]) - MAX_TILT), 3.0 * max(0.0, abs(rot[2, 1]) - MAX_TILT)],
            [0.1 * rot[2, 0], 0.1 * rot[2, 1]],
        ])  # fmt: skip

    def solve(self, xy: np.ndarray, axis: np.ndarray, height: float, lift: float = 0.0,
              starts: list[np.ndarray] | None = None) -> tuple[np.ndarray, float]:  # fmt: skip
        """Joint positions that put the fork at (``xy``, the bar's height), prongs along ``axis``."""
        from scipy.optimize import least_squares

        best = None
        for start in starts or [self.q]:
            r = least_squares(self._residual, np.clip(start, self.lo, self.hi), bounds=(self.lo, self.hi),
                              args=(xy, axis, height, lift), max_nfev=200)  # fmt: skip
            if best is None or r.cost < best.cost:
                best = r
        assert best is not None
        return best.x, float(best.cost)

    def pose(
        self, obs: dict[str, np.ndarray], depth: float, corner: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(fork position xy, prong direction) with the object ``depth`` into the corner."""
        obj, goal = obs["object_state"][:2], obs["object_state"][3:5]
        line = goal - obj
        u = line / max(float(np.linalg.norm(line)), 1e-9)
        side = self.corner if corner is None else corner
        prongs = _turn(u, side * np.pi / 4)  # the corner's bisector along u
        reach = self.object_radius + self.bar_radius - depth
        lateral = side * (self.prong_offset - reach)
        return obj - reach * prongs - lateral * _turn(prongs, np.pi / 2), prongs

    def path_cost(self, obs: dict[str, np.ndarray], corner: int, q: np.ndarray) -> float:
        """Largest IK cost of the pushing poses along the rest of the push, warm-started from
        ``q`` (the push keeps to one IK branch): the object at ``PATH_POINTS`` points from where it
        is to where the push ends."""
        state = obs["object_state"].copy()
        obj, goal = state[:2].copy(), state[3:5]
        line = goal - obj
        stop = max(0.0, 1.0 - HOLD_RADIUS / max(float(np.linalg.norm(line)), 1e-9))
        worst = 0.0
        for s in np.linspace(0.0, stop, PATH_POINTS):
            state[:2] = obj + s * line
            q, cost = self.solve(*self.pose({"object_state": state}, PUSH_DEPTH, corner), float(state[2]), starts=[q])
            worst = max(worst, cost)
        return worst

    def approach(
        self, obs: dict[str, np.ndarray], starts: list[np.ndarray], whole_push: bool = False
    ) -> tuple[float, int, np.ndarray]:
        """(IK cost, corner, joint positions above the object) of the best way to come at it;
        with ``whole_push`` the cost is the worst along the push that follows (``path_cost``)."""
        height = float(obs["object_state"][2])
        options = []
        for corner in CORNERS:
            xy, axis = self.pose(obs, -APPROACH_GAP, corner)
            q_push, cost = self.solve(xy, axis, height, starts=starts)
            if whole_push:
                cost = max(cost, self.path_cost(obs, corner, q_push))
            options.append((cost, corner, q_push, xy, axis))
        cost, corner, q_push, xy, axis = min(options, key=lambda o: o[0])
        return cost, corner, self.solve(xy, axis, height, LIFT, starts=[q_push])[0]

    def _starts(self, q: np.ndarray) -> list[np.ndarray]:
        """IK starts for a new approach: ``q`` and eight drawn within the joint ranges."""
        return [q] + [self.rng.uniform(self.lo, self.hi) for _ in range(8)]

    def reset(self, obs: dict[str, np.ndarray], seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        q = obs["joint_states"]
        cost, corner, q_above = self.approach(obs, self._starts(q))
        self.reset_state(q, corner)
        self.ik_cost, self.q_above = cost, q_above

    def _come_again(self, obs: dict[str, np.ndarray], cost: float, whole_push: bool = False) -> bool:
        """Out of reach at ``cost``: start a new approach if another corner or branch reaches."""
        new_cost, corner, q_above = self.approach(obs, self._starts(self.q), whole_push)
        if new_cost > min(0.5 * REACH_COST, SWITCH_RATIO * cost):
            return False  # nothing reaches it better: keep pressing as near as the arm gets
        self.corner, self.q_above, self.ik_cost = corner, q_above, new_cost
        self.phase, self.k, self.approaches = "lift", 0, self.approaches + 1
        self.to_goal = []
        x, _ = self.forward(self.q)
        self.lift_xy = x[:2]
        return True

    def depth(self) -> float:
        """How deep to press: ``PUSH_DEPTH``, less while a push after a jump runs slow."""
        if not self.jumped or len(self.to_goal) <= SPEED_FRAMES:
            return PUSH_DEPTH
        speed = (self.to_goal[-SPEED_FRAMES - 1] - self.to_goal[-1]) / (SPEED_FRAMES * self.frame_s)
        return PUSH_DEPTH - float(np.clip(DEPTH_GAIN * (SPEED_WANT - speed), 0.0, DEPTH_LESS))

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Joint targets for this frame."""
        height = float(obs["object_state"][2])
        self.k += 1
        seen = obs["object_state"][[0, 1, 3, 4]]
        if self.seen is not None and float(np.abs(seen - self.seen).max()) > JUMP:
            self.jumped = self.check_reach = True  # seen in any phase, acted on once pushing
        self.seen = seen
        if self.phase == "lift":  # straight up from where the fork is, then swing over
            _, rot = self.forward(self.q)
            lift = LIFT * min(1.0, self.k / LIFT_FRAMES)
            self.q = self.solve(self.lift_xy, rot[:2, 0], height, lift)[0]
            if self.k >= LIFT_FRAMES:
                self.phase, self.k, self.q_start = "swing", 0, self.q.copy()
            return self.q.copy()
        if self.phase == "swing":
            w = min(1.0, self.k / TRANSIT_FRAMES)
            self.q = (1 - w) * self.q_start + w * self.q_above
            if w >= 1 and np.linalg.norm(obs["joint_states"] - self.q_above) < 0.1:
                self.phase, self.k = "descend", 0
            return self.q.copy()
        if self.phase == "descend":
            lift = max(0.0, LIFT * (1 - self.k / DESCEND_FRAMES))
            self.q = self.solve(*self.pose(obs, -APPROACH_GAP), height, lift)[0]
            if lift == 0:
                self.phase = "push"
            return self.q.copy()
        self.to_goal.append(float(np.linalg.norm(seen[2:] - seen[:2])))
        near = self.to_goal[-1] < HOLD_RADIUS
        self.phase = "hold" if near else "push"
        q, cost = self.solve(*self.pose(obs, -0.005 if near else self.depth()), height)
        if self.check_reach:  # the push starts over from here: will this corner reach along all of it?
            self.check_reach = False
            whole = max(cost, self.path_cost(obs, self.corner, self.q))
            if whole > REACH_COST and self._come_again(obs, whole, whole_push=True):
                return self.act(obs)
        stalled = len(self.to_goal) > STALL_FRAMES and self.to_goal[-STALL_FRAMES - 1] - self.to_goal[-1] < STALL_GAIN
        if cost > REACH_COST and stalled and not near and self._come_again(obs, cost):
            return self.act(obs)
        self.q = q
        return self.q.copy()
