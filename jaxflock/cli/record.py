"""``jaxflock record``: fly the leader with the arrow keys and save the path."""

from __future__ import annotations

import os
import sys

import numpy as np

from ..parity.bullet_env import BulletFlockEnv
from ..parity.viewer import display_problem, gui_key_events, record_flight
from ..sim.paths import LeaderPath
from ..sim.scene import Scene
from ..task.policies import BoidsPolicy
from .args import CliError


def run(args) -> int:
    if not args.out.endswith(".json"):
        raise CliError(f"--out must be a .json file, got {args.out!r}")
    if display_problem():
        raise CliError(f"record needs a display for the PyBullet window ({display_problem()})")
    scene = Scene.reference(args.obstacles, n_drones=args.drones)
    start = scene.starts[0]
    placeholder = LeaderPath(np.zeros(args.max_steps, np.int8), start)
    bullet = BulletFlockEnv(scene, placeholder, gui=True)
    policy = BoidsPolicy.option(4)

    def fly(code: int) -> bool:
        bullet.step(policy, leader_code=code)
        bullet.chase_camera()
        return not bullet.done

    print("arrow keys steer the leader (left/right: yaw, up/down: pitch); q or Esc stops", file=sys.stderr)
    try:
        path = record_flight(
            gui_key_events(bullet, 1.0 / args.fps),
            start,
            args.max_steps,
            on_code=fly,
            name=os.path.splitext(os.path.basename(args.out))[0],
        )
    finally:
        bullet.close()
    path.save(args.out)
    print(f"wrote {args.out} ({len(path)} steps); fly it with: jaxflock simulate --path {args.out}")
    return 0
