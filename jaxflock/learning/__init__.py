"""Learning: the per-drone RL environment, training sets, PPO, checkpoints and
the brax adapter for the centralised approach."""

import contextlib
import io

# brax imports mujoco.mjx, which prints two lines to stdout when its optional
# GPU package 'warp' is absent; keep them out of our output.
with contextlib.redirect_stdout(io.StringIO()):
    try:
        import mujoco.mjx  # noqa: F401
    except ImportError:
        pass
