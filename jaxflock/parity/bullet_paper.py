"""The PyBullet reference environment under the paper's rules (SPEC 7).

Built as the paper's code built its world, and deciding every contact by
PyBullet's own broadphase query:

- each drone's collision shape is the cone mesh of SPEC 7 (tip at body
  (0.5, 0, 0), base a 16-gon of radius 0.1 at x = 0; ``data/meshes/paper_cone.obj``,
  loaded by PyBullet as its convex hull), posed by
  ``getQuaternionFromEuler([a, 0, b])`` (members: ``b = atan2(d_z, d_x)``,
  ``a = atan2(d_y, hypot(d_x, d_z))``; the leader: its path yaw and pitch);
  the body's axis is therefore not the drone's direction, which this class
  keeps beside the body;
- the floor is pybullet_data's ``plane.urdf`` and a box of half extents
  (800, 400, 0.1) at (700, 0, 0); obstacles are the sphere bodies;
- one step is sequential: leader first, then the members in index order;
  each steers from the others' current bodies, is tested at its position
  before it moves by ``getOverlappingObjects`` over the cube of half-size
  0.0001 around its centre (any other body found removes it: floor bodies
  kind floor, obstacles kind obstacle, drones kind drone), and is parked at
  (-1, -1, -1) if removed, else moved with ``resetBasePositionAndOrientation``.

Actions come from the step's snapshot, as in :mod:`jaxflock.sim.sequential`.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pybullet
import pybullet_data

from ..sim.rules import FLOOR_Z, PAPER, PARK, QUERY_HALF
from .bullet_env import (
    DRONE,
    FLOOR,
    NONE,
    OBSTACLE,
    RULE_ENVIRONMENTS,
    BulletFlockEnv,
    _contact_rules,
    bullet_approaches,
)

#: The cone of SPEC 7 as a mesh file of ours (its vertices are SPEC 7's, vertex 0 the tip).
CONE_MESH = os.path.join(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", "meshes", "paper_cone.obj"
)


def cone_vertices(path: str = CONE_MESH) -> list[list[float]]:
    """The vertices [17, 3] of the mesh file."""
    with open(path) as fh:
        return [[float(x) for x in line.split()[1:4]] for line in fh if line.startswith("v ")]


CONE_VERTICES = cone_vertices()


def paper_quaternion(direction: np.ndarray) -> list[float]:
    """A member's body orientation in the paper's convention (SPEC 7)."""
    dx, dy, dz = (float(v) for v in direction)
    return list(pybullet.getQuaternionFromEuler([math.atan2(dy, math.hypot(dx, dz)), 0.0, math.atan2(dz, dx)]))


class BulletPaperEnv(BulletFlockEnv):
    """SPEC 7 in PyBullet (returned by ``BulletFlockEnv(..., rules=Rules.paper())``)."""

    RULES = PAPER
    AVOIDANCES = ("bodies", "drones", "obstacles")
    #: The box contacts it builds: as built, or (``boxes-stepped``) stepped once.
    CONTACTS = ("boxes", "boxes-stepped")

    @classmethod
    def _implements(cls, rules) -> bool:
        return rules.contacts in cls.CONTACTS and super()._implements(
            dataclasses.replace(rules, contacts=cls.RULES.contacts)
        )

    def _build(self, visuals: bool):
        super()._build(visuals)
        pb = self.pb
        pb.removeBody(self.plane)
        pb.setAdditionalSearchPath(pybullet_data.getDataPath())
        self.plane = pb.loadURDF("plane.urdf")
        box = pb.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[800, 400, 0.1])
        self.floor_box = pb.createMultiBody(0, box, basePosition=[700, 0, 0])
        self.floor_bodies = {self.plane, self.floor_box}
        self._drone_shape = pb.createCollisionShape(pybullet.GEOM_MESH, fileName=CONE_MESH)
        if self.rules.contacts == "boxes-stepped":
            # the paper's world is stepped: each stepSimulation gives every body's broadphase box,
            # static ones too, the contact threshold (0.02). One step without gravity does it here;
            # the drones are placed afterwards by set_state, which resets their poses and velocities
            pb.setGravity(0, 0, 0)
            pb.stepSimulation()

    def _orientation(self, i: int, direction: np.ndarray) -> list[float]:
        if i == 0:
            return list(pybullet.getQuaternionFromEuler([self.pitch, 0.0, self.yaw]))
        return paper_quaternion(direction)

    def set_state(self, pos, dirs, alive, yaw: float, pitch: float, t: int):
        self.yaw, self.pitch = float(yaw), float(pitch)
        super().set_state(pos, dirs, alive, yaw, pitch, t)
        self._dirs = np.asarray(dirs, dtype=np.float64).reshape(self.n, 3).copy()
        for i, body in enumerate(self.drone_ids):
            if body is not None:
                # a moved body's broadphase box carries Bullet's contact threshold: move each
                # once, so every box is the box a stepped drone has (the paper's drones had moved)
                self.pb.resetBasePositionAndOrientation(body, [float(v) for v in pos[i]], self._orientation(i, dirs[i]))

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        pos = self._dead_pos.copy()
        dirs = self._dead_dir.copy()
        for i, body in enumerate(self.drone_ids):
            if body is not None:
                pos[i] = self.pb.getBasePositionAndOrientation(body)[0]
                dirs[i] = self._dirs[i]
        return pos, dirs

    def _contact_kind(self, i: int, body: int, p: np.ndarray) -> int:
        """Drone i's test at its centre ``p`` (before it moves), by PyBullet's broadphase."""
        if p[2] < FLOOR_Z:
            return FLOOR
        found = {b for b in self._candidates(p, QUERY_HALF)} - {body}
        if any(b in self._drone_index for b in found):
            return DRONE
        if any(b in self.obstacle_centre for b in found):
            return OBSTACLE
        if found & self.floor_bodies:
            return FLOOR
        return NONE

    def step_sequential(self, steer_row, leader_code: int | None = None, snapshot: dict | None = None) -> np.ndarray:
        """One sequential step; ``steer_row(i, per_i) -> [3]`` gives member i's
        new direction from its view ``per_i`` (``snapshot``: the step's
        perception, whose principle vectors fill the other rows). Returns
        removal kinds [N]."""
        if self.done:
            return np.zeros(self.n, np.int8)
        snapshot_principles = (snapshot or self.perceive())["principles"]
        speed = self.world.speed
        pos, _ = self.poses()
        vel = speed * self._dirs
        start_alive = self.alive
        vel[~start_alive] = 0.0
        kinds = np.zeros(self.n, np.int8)
        removed_pos = pos.copy()
        for i, body in enumerate(self.drone_ids):
            if body is None:
                continue
            if i == 0:
                new_dir = self._leader_direction(leader_code)
            else:
                # as the JAX step: drone i's own principle vectors now, the others' from the snapshot
                principles = snapshot_principles.copy()
                principles[i] = self._principles_of(i, pos, vel)[0]
                view = {"pos": pos, "dir": self._dirs, "alive": start_alive, "principles": principles}
                new_dir = steer_row(i, view)
            kind = self._contact_kind(i, body, pos[i])
            if kind != NONE:
                kinds[i] = kind
                removed_pos[i] = pos[i]
                pos[i] = PARK
                vel[i] = 0.0
                self.pb.resetBasePositionAndOrientation(body, list(PARK), self._orientation(i, self._dirs[i]))
                continue
            pos[i] = pos[i] + speed * new_dir
            vel[i] = speed * new_dir
            self._dirs[i] = new_dir
            self.pb.resetBasePositionAndOrientation(body, pos[i].tolist(), self._orientation(i, new_dir))
            pos[i] = self.pb.getBasePositionAndOrientation(body)[0]
        for i in np.flatnonzero(kinds):
            self._dead_pos[i], self._dead_dir[i] = removed_pos[i], self._dirs[i]
            self.pb.removeBody(self.drone_ids[i])
            self.drone_ids[i] = None
            self.removed_at[i] = self.t
            self.removal_kind[i] = kinds[i]
        self._drone_index = {b: i for i, b in enumerate(self.drone_ids) if b is not None}
        self.t += 1
        self.done = kinds[0] != NONE or self.t >= len(self.path)
        return kinds

    def step(self, policy, key=None, leader_code: int | None = None) -> np.ndarray:
        """One sequential step with a policy object: actions from the snapshot."""
        if self.done:
            return np.zeros(self.n, np.int8)
        per, action = self._snapshot_action(policy, key)

        def steer_row(i, view):
            return bullet_approaches.steer(self, policy.approach, action, view)[i]

        return self.step_sequential(steer_row, leader_code, per)

    def step_directions(self, member_dirs: np.ndarray, per: dict | None = None, leader_code: int | None = None):
        """One sequential step with fixed member directions [N, 3] (row 0 ignored)."""
        dirs = np.asarray(member_dirs, dtype=np.float64)
        return self.step_sequential(lambda i, view: dirs[i], leader_code, per)


for _contacts in BulletPaperEnv.CONTACTS:
    RULE_ENVIRONMENTS[_contact_rules(dataclasses.replace(PAPER, contacts=_contacts))] = BulletPaperEnv
