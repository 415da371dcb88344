"""The PyBullet reference environment: SPEC 3 on real PyBullet bodies.

Built from the same :class:`~jaxflock.sim.scene.Scene` and
:class:`~jaxflock.sim.paths.LeaderPath` as the JAX environment, but independent of
its maths: it never calls the JAX step, geometry or observation functions.

- Bodies: the floor a plane; each obstacle a static sphere of its radius; each
  drone a sphere of radius r_d with the paper's cone as its visual.
- Poses live in PyBullet: each step reads them back
  (``getBasePositionAndOrientation``; the direction is the body's local +x axis)
  and writes the new ones with ``resetBasePositionAndOrientation`` (no physics step).
- Candidates come from PyBullet's broadphase (``getOverlappingObjects`` over the
  AABB of radius R), collisions from its narrowphase (``getClosestPoints`` with a
  negative contact distance); removed drones leave the world (``removeBody``).

Everything here is float64 numpy (PyBullet is built in double precision).
Policies are the JAX policy objects: the shipped approaches' observations are
built from PyBullet state and their actions turned into directions by SPEC
3.4 in this package's own numpy code; any other approach is replayed through
its own ``observe`` and ``steer`` on a snapshot of PyBullet's state
(:mod:`jaxflock.parity.bullet_approaches`).
"""

from __future__ import annotations

import dataclasses
import math
import weakref

import numpy as np
import pybullet
from pybullet_utils import bullet_client

from ..runtime import quiet_native_stdout
from ..sim.paths import LeaderPath
from ..sim.rules import DEFAULT, Rules, check_rules
from ..sim.scene import Scene
from ..task import approaches as approach_defs
from . import bullet_approaches

NONE, FLOOR, OBSTACLE, DRONE = 0, 1, 2, 3
CODE_TURNS = {0: (0, 0), 1: (0, 1), 2: (-1, 0), 3: (0, -1), 4: (1, 0)}
LEADER_RGBA = (0.85, 0.15, 0.15, 1.0)
MEMBER_RGBA = (0.15, 0.35, 0.9, 1.0)
OBSTACLE_RGBA = (0.2, 0.7, 0.25, 1.0)
TWO_PI = 2.0 * math.pi
EPS = 1e-12


def cone_mesh(length: float = 0.5, radius: float = 0.1, segments: int = 16):
    """Vertices and triangle indices of a cone along +x: base at x=0, tip at x=length."""
    angles = np.linspace(0.0, TWO_PI, segments, endpoint=False)
    ring = [[0.0, radius * math.cos(a), radius * math.sin(a)] for a in angles]
    vertices = ring + [[length, 0.0, 0.0], [0.0, 0.0, 0.0]]
    tip, centre = segments, segments + 1
    indices = []
    for k in range(segments):
        nxt = (k + 1) % segments
        indices += [k, nxt, tip, nxt, k, centre]
    return vertices, indices


def quaternion_for(direction: np.ndarray) -> list[float]:
    """Orientation whose local +x axis points along ``direction``."""
    d = np.asarray(direction, dtype=np.float64)
    yaw = math.atan2(d[1], d[0])
    pitch = math.atan2(d[2], math.hypot(d[0], d[1]))
    return list(pybullet.getQuaternionFromEuler([0.0, -pitch, yaw]))


def direction_of(quaternion) -> np.ndarray:
    """The local +x axis of an orientation (first column of its matrix)."""
    m = pybullet.getMatrixFromQuaternion(quaternion)
    d = np.array([m[0], m[3], m[6]], dtype=np.float64)
    return d / np.linalg.norm(d)


def _disconnect(client) -> None:
    try:
        client.disconnect()
    except pybullet.error:
        pass


def _unit_or(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = math.sqrt(float(v @ v))
    return v / n if n >= EPS else fallback


#: Reference environments of other rule sets, by rule set (each module that
#: defines one registers it; ``jaxflock.parity`` imports them all).
RULE_ENVIRONMENTS: dict = {}


def _contact_rules(rules: Rules) -> Rules:
    """``rules`` without its avoidance: what picks the PyBullet class."""
    return dataclasses.replace(rules, avoidance=DEFAULT.avoidance)


class BulletFlockEnv:
    """SPEC 3 in PyBullet.

    Args:
      scene: the scene (the same object the JAX environment is built from).
      path: a path name, file or :class:`LeaderPath`.
      gui: open PyBullet's window (needs a display) instead of DIRECT mode.
      visuals: give bodies their visual shapes (needed for GUI and video).
      rules: :data:`jaxflock.sim.rules.DEFAULT` (SPEC 3, this class) or
        ``Rules.paper()`` (SPEC 7: :class:`~jaxflock.parity.bullet_paper.BulletPaperEnv`,
        which the constructor then returns).
    """

    def __new__(cls, scene: Scene, path="test", gui: bool = False, visuals: bool = True, rules: Rules = DEFAULT):
        rules = check_rules(rules)
        if cls is BulletFlockEnv and not cls._implements(rules):
            cls = RULE_ENVIRONMENTS.get(_contact_rules(rules), cls)  # the class's own check refuses the rest
        return super().__new__(cls)

    def __init__(self, scene: Scene, path="test", gui: bool = False, visuals: bool = True, rules: Rules = DEFAULT):
        self.rules = self._check_rules(rules)
        self.scene = scene
        self.world = scene.world
        self.path = LeaderPath.load(path)
        self.gui = gui
        with quiet_native_stdout():  # PyBullet's C code prints "argv[0]=" on connect
            self.pb = bullet_client.BulletClient(connection_mode=pybullet.GUI if gui else pybullet.DIRECT)
        # disconnect when collected or at exit, while the interpreter still works
        self._finalizer = weakref.finalize(self, _disconnect, self.pb)
        if gui:
            self.pb.configureDebugVisualizer(pybullet.COV_ENABLE_GUI, 0)
        self.n = scene.n_drones
        self._build(visuals)
        self.reset()

    #: The rule set this class implements (a subclass per other rule set), and
    #: the avoidance modes it takes with it (its own query on its own bodies:
    #: this world's floor is one plane, not the paper's two floor bodies).
    RULES = DEFAULT
    AVOIDANCES = ("drones", "obstacles")

    @classmethod
    def _implements(cls, rules: Rules) -> bool:
        return _contact_rules(rules) == _contact_rules(cls.RULES) and rules.avoidance in cls.AVOIDANCES

    @classmethod
    def _check_rules(cls, rules: Rules) -> Rules:
        rules = check_rules(rules)
        if not cls._implements(rules):
            raise ValueError(
                f"rules {rules.name!r}: the PyBullet reference implements the default rules (avoidance of drones "
                "or obstacles) and the paper's (avoidance of bodies, drones or obstacles)"
            )
        return rules

    # ---------------------------------------------------------------- world
    def _build(self, visuals: bool):
        pb = self.pb
        self.plane = pb.createMultiBody(0, pb.createCollisionShape(pybullet.GEOM_PLANE))
        self.floor_bodies: set = set()  # the paper's world has two (bullet_paper); avoidance may see them
        self.obstacle_ids: list[int] = []
        self.obstacle_centre: dict[int, np.ndarray] = {}
        self.obstacle_radius: dict[int, float] = {}
        render = self.gui or visuals
        for c, r in zip(self.scene.centres, self.scene.radii):
            col = pb.createCollisionShape(pybullet.GEOM_SPHERE, radius=float(r))
            vis = pb.createVisualShape(pybullet.GEOM_SPHERE, radius=float(r), rgbaColor=OBSTACLE_RGBA) if render else -1
            body = pb.createMultiBody(0, col, vis, basePosition=[float(v) for v in c])
            self.obstacle_ids.append(body)
        for body, r in zip(self.obstacle_ids, self.scene.radii):
            # obstacles never move: read their poses from PyBullet once
            self.obstacle_centre[body] = np.array(pb.getBasePositionAndOrientation(body)[0], dtype=np.float64)
            self.obstacle_radius[body] = float(r)
        self._drone_shape = pb.createCollisionShape(pybullet.GEOM_SPHERE, radius=self.world.drone_radius)
        if render:
            vertices, indices = cone_mesh()
            self._visual = {
                True: pb.createVisualShape(
                    pybullet.GEOM_MESH, vertices=vertices, indices=indices, rgbaColor=LEADER_RGBA
                ),
                False: pb.createVisualShape(
                    pybullet.GEOM_MESH, vertices=vertices, indices=indices, rgbaColor=MEMBER_RGBA
                ),
            }
        else:
            self._visual = {True: -1, False: -1}
        self.drone_ids: list[int | None] = [None] * self.n

    def _place_drones(self, pos: np.ndarray, dirs: np.ndarray, alive: np.ndarray):
        pb = self.pb
        for i in range(self.n):
            if self.drone_ids[i] is not None:
                pb.removeBody(self.drone_ids[i])
                self.drone_ids[i] = None
            if alive[i]:
                self.drone_ids[i] = pb.createMultiBody(
                    0,
                    self._drone_shape,
                    self._visual[i == 0],
                    basePosition=[float(v) for v in pos[i]],
                    baseOrientation=quaternion_for(dirs[i]),
                )
        self._drone_index = {b: i for i, b in enumerate(self.drone_ids) if b is not None}
        self._dead_pos = np.asarray(pos, dtype=np.float64).copy()
        self._dead_dir = np.asarray(dirs, dtype=np.float64).copy()

    def close(self):
        self._finalizer()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---------------------------------------------------------------- state
    def reset(self, start_step: int = 0):
        """Start state: the swarm around the leader's pose at ``start_step``."""
        traj = self.path.trajectory(self.world)
        yaw, pitch = self.path.angles(self.world)
        k = int(start_step)
        offsets = self.scene.starts - self.scene.starts[0]
        pos = traj[k] + offsets if k else self.scene.starts + (self.path.start - self.scene.starts[0])
        heading = np.array(
            [math.cos(pitch[k]) * math.cos(yaw[k]), math.cos(pitch[k]) * math.sin(yaw[k]), math.sin(pitch[k])]
        )
        self.set_state(pos, np.tile(heading, (self.n, 1)), np.ones(self.n, bool), yaw[k], pitch[k], k)

    def set_state(self, pos, dirs, alive, yaw: float, pitch: float, t: int):
        """Put the world into an arbitrary state (drones re-created as bodies)."""
        pos = np.asarray(pos, dtype=np.float64).reshape(self.n, 3)
        dirs = np.asarray(dirs, dtype=np.float64).reshape(self.n, 3)
        alive = np.asarray(alive, dtype=bool).reshape(self.n)
        self._place_drones(pos, dirs, alive)
        self.yaw, self.pitch, self.t = float(yaw), float(pitch), int(t)
        self.removed_at = np.where(alive, -1, 0)
        self.removal_kind = np.zeros(self.n, np.int8)
        self.done = (not alive[0]) or self.t >= len(self.path)

    @property
    def alive(self) -> np.ndarray:
        return np.array([b is not None for b in self.drone_ids])

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions and unit directions [N, 3] read from the bodies (dead drones:
        where they were removed)."""
        pos = self._dead_pos.copy()
        dirs = self._dead_dir.copy()
        for i, body in enumerate(self.drone_ids):
            if body is not None:
                p, q = self.pb.getBasePositionAndOrientation(body)
                pos[i] = p
                dirs[i] = direction_of(q)
        return pos, dirs

    # ------------------------------------------------------------ perception
    def _candidates(self, point: np.ndarray, half: float) -> list[int]:
        lo = [float(v - half) for v in point]
        hi = [float(v + half) for v in point]
        return [body for body, _link in (self.pb.getOverlappingObjects(lo, hi) or ())]

    def perceive(self) -> dict:
        """Everything the principles and observations need, from PyBullet state.

        Returns a dict of [N, ...] float64 arrays: ``principles`` [N, 5, 3],
        ``neighbours`` [N, 10, 4], ``obstacles`` [N, 5, 4], ``pos``, ``dir``,
        ``alive``.
        """
        pos, dirs = self.poses()
        alive = self.alive
        vel = self.world.speed * dirs
        principles = np.zeros((self.n, 5, 3))
        neighbours = np.zeros((self.n, approach_defs.N_NEIGHBOURS, 4))
        obstacles = np.zeros((self.n, approach_defs.N_OBSTACLES, 4))
        for i in range(1, self.n):
            if not alive[i]:
                continue
            me = pos[i]
            principles[i], drones, obst = self._principles_of(i, pos, vel)
            for slot, (d, j) in enumerate(sorted(drones)[: approach_defs.N_NEIGHBOURS]):
                neighbours[i, slot] = [d, *((pos[j] - me) / d)] if d > 0 else 0.0
            near = sorted((d, b) for d, b in obst if d > 0)[: approach_defs.N_OBSTACLES]
            for slot, (d, body) in enumerate(near):
                obstacles[i, slot] = [d, *((self.obstacle_centre[body] - me) / d)]
        return {
            "pos": pos,
            "dir": dirs,
            "alive": alive,
            "principles": principles,
            "neighbours": neighbours,
            "obstacles": obstacles,
        }

    def _principles_of(self, i: int, pos: np.ndarray, vel: np.ndarray):
        """Drone i's five principle vectors [5, 3] at positions ``pos`` (the
        bodies' own, as PyBullet's broadphase finds them), with its drone and
        obstacle neighbours as (distance, index or body) lists."""
        R = self.world.perception_radius
        me = pos[i]
        drones, obst, floor = [], [], []
        for body in self._candidates(me, R):
            j = self._drone_index.get(body)
            if j is not None:
                if j != i:
                    d = float(np.linalg.norm(pos[j] - me))
                    if d < R:
                        drones.append((d, j))
            elif body in self.obstacle_centre:
                c = self.obstacle_centre[body]
                d = float(np.linalg.norm(me - c))
                if d < R:
                    obst.append((d, body))
            elif body in self.floor_bodies:  # its base position, as the paper's code reads it
                base = np.asarray(self.pb.getBasePositionAndOrientation(body)[0], float)
                d = float(np.linalg.norm(me - base))
                if d < R:
                    floor.append((d, base))
        out = np.zeros((5, 3))
        if drones:
            idx = [j for _, j in drones]
            out[0] = np.mean(vel[idx], axis=0) - vel[i]
            out[1] = np.mean(pos[idx] - me, axis=0)
            out[2] = np.sum(me - pos[idx], axis=0)
        out[3] = pos[0] - me
        a = np.zeros(3)  # SPEC 3.3: obstacles, then (by the rules) drones, then floor bodies
        for d, body in obst:
            if d > 0:
                a += (me - self.obstacle_centre[body]) / d * (R - d) / R
        if self.rules.avoidance in ("drones", "bodies"):
            for d, j in drones:
                if d > 0:
                    a += (me - pos[j]) / d * (R - d) / R
        if self.rules.avoidance == "bodies":
            for d, base in floor:
                if d > 0:
                    a += (me - base) / d * (R - d) / R
        out[4] = _unit_or(a, np.zeros(3))
        return out, drones, obst

    def observation(self, approach, per: dict | None = None) -> np.ndarray:
        """Observation of ``approach`` (a value or a registered name) from
        PyBullet's state (:mod:`jaxflock.parity.bullet_approaches`)."""
        return bullet_approaches.observe(self, approach, per or self.perceive())

    # --------------------------------------------------------------- steering
    def _member_directions(self, approach, action: np.ndarray, per: dict) -> np.ndarray:
        """SPEC 3.4 for every alive member (rows of others untouched)."""
        return bullet_approaches.steer(self, approach, action, per)

    def _leader_direction(self, code: int | None = None) -> np.ndarray:
        code = int(self.path.codes[self.t]) if code is None else int(code)
        dyaw, dpitch = CODE_TURNS[code]
        if dyaw:
            self.yaw = (self.yaw + dyaw * self.world.turn_rate) % TWO_PI
        if dpitch:
            self.pitch = (self.pitch + dpitch * self.world.turn_rate) % TWO_PI
        cp = math.cos(self.pitch)
        return np.array([cp * math.cos(self.yaw), cp * math.sin(self.yaw), math.sin(self.pitch)])

    # ------------------------------------------------------------------ step
    def _collision_kinds(self, alive: np.ndarray) -> np.ndarray:
        """Removal kind per drone from the narrowphase, at the current poses."""
        rd = self.world.drone_radius
        kinds = np.zeros(self.n, np.int8)
        for i, body in enumerate(self.drone_ids):
            if body is None or not alive[i]:
                continue
            p, _ = self.pb.getBasePositionAndOrientation(body)
            floor = obstacle = drone = False
            for other in self._candidates(np.asarray(p), rd):
                if other == body:
                    continue
                # contact distance = centre distance - both radii: negative means overlap
                if any(pt[8] < 0 for pt in self.pb.getClosestPoints(body, other, 0.0)):
                    if other == self.plane:
                        floor = True
                    elif other in self.obstacle_centre:
                        obstacle = True
                    elif other in self._drone_index and i != 0:
                        # SPEC 3.8: the member touching the leader goes, the leader stays
                        drone = True
            kinds[i] = DRONE if drone else OBSTACLE if obstacle else FLOOR if floor else NONE
        return kinds

    def step(self, policy, key=None, leader_code: int | None = None) -> np.ndarray:
        """One synchronous step with a policy object; returns removal kinds [N].

        ``leader_code`` overrides the path's code for this step (live steering).
        """
        if self.done:
            return np.zeros(self.n, np.int8)
        per, action = self._snapshot_action(policy, key)
        return self.step_directions(self._member_directions(policy.approach, action, per), per, leader_code)

    def _snapshot_action(self, policy, key) -> tuple[dict, np.ndarray]:
        """The perception of the current state and the policy's actions [N, A] on it."""
        import jax
        import jax.numpy as jnp

        from ..sim.params import float_dtype

        per = self.perceive()
        obs = jnp.asarray(self.observation(policy.approach, per), dtype=float_dtype())
        key = jax.random.PRNGKey(0) if key is None else key
        return per, np.asarray(policy.act(obs, key), dtype=np.float64)

    def step_directions(
        self, member_dirs: np.ndarray, per: dict | None = None, leader_code: int | None = None
    ) -> np.ndarray:
        """One step with given member directions [N, 3] (row 0 ignored)."""
        if self.done:
            return np.zeros(self.n, np.int8)
        per = per or self.perceive()
        alive = per["alive"]
        new_dirs = np.asarray(member_dirs, dtype=np.float64).copy()
        new_dirs[0] = self._leader_direction(leader_code)
        speed = self.world.speed
        for i, body in enumerate(self.drone_ids):
            if body is not None:
                new_pos = per["pos"][i] + speed * new_dirs[i]
                self.pb.resetBasePositionAndOrientation(body, new_pos.tolist(), quaternion_for(new_dirs[i]))
        kinds = self._collision_kinds(alive)
        pos, dirs = self.poses()
        for i in np.flatnonzero(kinds):
            self._dead_pos[i], self._dead_dir[i] = pos[i], dirs[i]
            self.pb.removeBody(self.drone_ids[i])
            self.drone_ids[i] = None
            self.removed_at[i] = self.t
            self.removal_kind[i] = kinds[i]
        self._drone_index = {b: i for i, b in enumerate(self.drone_ids) if b is not None}
        self.t += 1
        self.done = kinds[0] != NONE or self.t >= len(self.path)
        return kinds

    # ---------------------------------------------------------------- viewing
    def chase_camera(self, distance: float = 6.0):
        """Point the GUI camera from behind the leader."""
        pos, dirs = self.poses()
        yaw = math.degrees(math.atan2(dirs[0, 1], dirs[0, 0])) - 90.0
        self.pb.resetDebugVisualizerCamera(distance, yaw, -15.0, pos[0].tolist())

    def render(self, width: int = 320, height: int = 240, distance: float = 6.0) -> np.ndarray:
        """An RGB frame [H, W, 3] from behind the leader with the software renderer."""
        pos, dirs = self.poses()
        target = pos[0]
        back = np.array([dirs[0, 0], dirs[0, 1], 0.0])
        back = back / (np.linalg.norm(back) or 1.0)
        eye = target - distance * back + np.array([0.0, 0.0, 0.3 * distance])
        view = self.pb.computeViewMatrix(eye.tolist(), target.tolist(), [0, 0, 1])
        proj = self.pb.computeProjectionMatrixFOV(60, width / height, 0.1, 200.0)
        _, _, rgba, _, _ = self.pb.getCameraImage(width, height, view, proj, renderer=pybullet.ER_TINY_RENDERER)
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3]
