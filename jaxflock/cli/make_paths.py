"""``jaxflock make-paths``: regenerate the shipped leader paths with the autopilot."""

from __future__ import annotations

from ..sim.autopilot import make_shipped_paths


def run(args) -> int:
    for file in make_shipped_paths(args.out):
        print(f"wrote {file}")
    return 0
