"""``jaxflock layouts``: the observation layouts of the learning approaches (markdown)."""

from __future__ import annotations

from ..outputs import atomic_file, check_output_file
from ..task.approaches import observation_tables

LAYOUTS_HEADER = """# Observation layouts

Generated from `jaxflock/task/approaches.py` by `jaxflock layouts --write docs/observations.md`
(a test checks that this file matches the code). Rows of the leader and of removed drones
are zero; the learner masks them out. Units: world units, steps, radians.

"""


def run(args) -> int:
    text = LAYOUTS_HEADER + observation_tables()
    if args.write:
        check_output_file(args.write, "--write")
        with atomic_file(args.write) as fh:
            fh.write(text)
        print(f"wrote {args.write}")
    else:
        print(text, end="")
    return 0
