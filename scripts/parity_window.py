"""Diagnose one re-synchronised parity window (docs/parity.md): per step, how far
PyBullet parts from JAX, and how far JAX parts from itself when one drone's x is
moved by one ulp at the window's start, with the closest pair of the drone that
parts first.

    python scripts/parity_window.py --option 4 --path train_3 --obstacles 1500 --start 700
"""

import argparse
import json
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxflock import BoidsPolicy, Scene  # noqa: E402
from jaxflock.parity.bullet_env import BulletFlockEnv  # noqa: E402
from jaxflock.task.env import FlockEnv  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--option", type=int, default=4)
    ap.add_argument("--path", default="train_3")
    ap.add_argument("--obstacles", type=int, default=1500)
    ap.add_argument("--start", type=int, default=700, help="the window's first step (a multiple of --window)")
    ap.add_argument("--window", type=int, default=100)
    ap.add_argument("--out", default=None, help="write the per-step errors as JSON here")
    args = ap.parse_args(argv)
    scene, policy = Scene.reference(args.obstacles), BoidsPolicy.option(args.option)
    env = FlockEnv(scene, args.path)
    state, key = env.reset(), jax.random.PRNGKey(0)
    chunk = env.compile_chunk(policy, args.window, state, key, record=True)
    while int(state.t) < args.start:  # the same chunks as `jaxflock replay --resync`
        state, key, _ = chunk(state, key, args.window)
    _, _, (_, (pos, alive)) = chunk(state, key, args.window)
    j_pos, j_alive = np.asarray(pos, np.float64), np.asarray(alive, bool)
    with BulletFlockEnv(scene, args.path, visuals=False) as bullet:
        bullet.set_state(
            np.asarray(state.pos), np.asarray(state.dir), np.asarray(state.alive), float(state.yaw),
            float(state.pitch), int(state.t),
        )  # fmt: skip
        b_pos = []
        for _ in range(args.window):
            bullet.step(policy, key)
            b_pos.append(bullet.poses()[0])
    err = np.linalg.norm(j_pos - np.asarray(b_pos), axis=-1) * j_alive
    first = int(np.argmax(err[-1]))
    rows = {"pybullet_vs_jax": err.max(axis=1).tolist()}
    for drone in sorted({first, int(np.argsort(np.linalg.norm(j_pos[0] - j_pos[0, first], axis=1))[1])}):
        p = np.asarray(state.pos).copy()
        p[drone, 0] = np.nextafter(p[drone, 0], np.inf)
        _, _, (_, (c_pos, _)) = chunk(state.replace(pos=jnp.asarray(p)), key, args.window)
        rows[f"jax_vs_jax_drone_{drone}_x_one_ulp"] = (
            (np.linalg.norm(j_pos - np.asarray(c_pos), axis=-1) * j_alive).max(axis=1).tolist()
        )
    d = np.linalg.norm(j_pos[:, :, None] - j_pos[:, None], axis=-1)[:, first]
    d[:, first] = np.inf
    d[~j_alive] = np.inf
    closest = d.min(axis=1)
    growth = err.max(axis=1)
    lo, hi = 30, args.window - 1
    rate = (np.log(growth[hi]) - np.log(max(growth[lo], 1e-300))) / (hi - lo)
    print(f"window {args.start}-{args.start + args.window - 1}: drone {first} parts first; its closest drone "
          f"{closest.min():.3f}-{closest.max():.3f} units away; error e-folds every {1 / rate:.1f} steps "
          f"(steps {lo}-{hi})")  # fmt: skip
    for k in (10, 30, 60, 80, args.window - 1):
        print(f"step {args.start + k}: " + ", ".join(f"{name} {v[k]:.1e}" for name, v in rows.items()))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(dict(vars(args), first_drone=first, closest=closest.tolist(), **rows), fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
