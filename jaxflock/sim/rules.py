"""Rule sets: how contacts remove drones and in which order drones update.

SPEC 3 (the default) and SPEC 7 (the paper's code) differ in four
independent switches, each a field of :class:`Rules`, so each difference can
be switched alone:

- ``contacts``: ``"spheres"`` (SPEC 3.6: spheres of radius r_d against the
  floor, the obstacle spheres and each other), ``"boxes"`` (SPEC 7: a
  drone's centre inside another body's broadphase box, as PyBullet's
  ``getOverlappingObjects`` decides it, the static bodies' boxes as built;
  see :func:`drone_boxes`) or ``"boxes-stepped"`` (the same in a world that
  has been stepped, as the paper's: every ``stepSimulation`` grows each static
  body's box by the contact threshold, so the obstacle cubes are centre +-
  (r + 0.02) and the floor bodies' boxes 0.02 larger; docs/paper_code.md);
- ``removal``: ``"both"`` (both drones of a touching pair are removed) or
  ``"one-sided"`` (only the drone whose centre lies in the other's box; for
  spheres, the one tested first: of lower index in a synchronous step, the
  one whose turn comes first in a sequential one);
- ``update``: ``"synchronous"`` (SPEC 3: all from one snapshot, contacts at
  the new positions) or ``"sequential"`` (SPEC 7: index order, leader first,
  each drone steering from the others' current positions and tested at its
  position before it moves; :func:`jaxflock.sim.update.advance`);
- ``leader``: ``"protected"`` (SPEC 3.8: never removed by a member) or
  ``"exposed"`` (SPEC 7: tested like a member; its removal ends the episode);
- ``avoidance``: what the avoidance vector steers away from (SPEC 3.3, as
  amended on 2026-12-20): ``"drones"`` (the obstacles and the other alive
  drones within R: the default), ``"bodies"`` (those and the two floor
  bodies' base positions, as the paper's code finds them: the paper's) or
  ``"obstacles"`` (obstacles only: the default before the amendment, kept so
  every earlier result reproduces bit for bit).

``Rules()`` is the default, ``Rules.paper()`` all four of SPEC 7. A rule set
is a value: pass it to :class:`~jaxflock.FlockEnv`, the evaluator, the
trainer's config and the PyBullet environment alike. This module is light
(no JAX): the command line parses rule sets with it; the geometry and the
removal rules in JAX are :mod:`jaxflock.sim.contacts`.

The box geometry is PyBullet's as measured (``tests/test_rules.py`` checks it
against PyBullet's own queries): a drone's box is Bullet's transformed local
box of the cone (x in [0, 0.5], y, z in [-0.1, 0.1]) with the convex margin
0.002 added in the cone's frame, grown by Bullet's contact-breaking threshold
0.02 that the broadphase adds to a moved body; obstacles are the cubes
centre +- r; the floor is the plane's and the floor box's boxes; the query is
a cube of half-size 0.0001 around the tested centre, overlap inclusive.
"""

from __future__ import annotations

import dataclasses
import math

#: Cone of SPEC 7: tip at body x = CONE_LENGTH, base radius CONE_RADIUS at x = 0.
CONE_LENGTH, CONE_RADIUS = 0.5, 0.1
#: Bullet's convex margin of the cone mesh, added to its local box in the cone's frame.
CONVEX_MARGIN = 0.002
#: Bullet's contact-breaking threshold, added to a moved body's broadphase box.
CONTACT_THRESHOLD = 0.02
#: Half-size of the query cube around a tested centre (the paper's code).
QUERY_HALF = 1e-4
#: Below this height a drone is removed with kind floor (the paper's code).
FLOOR_Z = 1e-4
#: The paper's two floor bodies as boxes (lo, hi): pybullet_data's plane.urdf
#: and the box of half extents (800, 400, 0.1) centred at (700, 0, 0).
FLOOR_BOXES = (
    ((-100.001, -100.001, -10.001), (100.001, 100.001, 0.001)),
    ((-100.0, -400.0, -0.1), (1500.0, 400.0, 0.1)),
)
#: The base positions of the paper's two floor bodies (plane.urdf's, the floor
#: box's): what its avoidance query steers away from when they are within R.
FLOOR_BASES = ((0.0, 0.0, 0.0), (700.0, 0.0, 0.0))
#: Where the sequential update parks a drone removed during the step.
PARK = (-1.0, -1.0, -1.0)

#: Removal kinds, as recorded in ``SwarmState.removal_kind``.
NONE, FLOOR, OBSTACLE, DRONE = 0, 1, 2, 3
KIND_NAMES = ("none", "floor", "obstacle", "drone")

CONTACTS = ("spheres", "boxes", "boxes-stepped")
REMOVALS = ("both", "one-sided")
UPDATES = ("synchronous", "sequential")
LEADERS = ("protected", "exposed")
AVOIDANCES = ("drones", "bodies", "obstacles")
#: The avoidance modes the CPU step kernel computes (with SPEC 3's contacts).
KERNEL_AVOIDANCES = ("drones", "obstacles")
_FIELDS = {"contacts": CONTACTS, "removal": REMOVALS, "update": UPDATES, "leader": LEADERS, "avoidance": AVOIDANCES}


@dataclasses.dataclass(frozen=True)
class Rules:
    """One rule set (static: each compiles its own program). See the module doc."""

    contacts: str = "spheres"
    removal: str = "both"
    update: str = "synchronous"
    leader: str = "protected"
    avoidance: str = "drones"

    def __post_init__(self):
        for name, allowed in _FIELDS.items():
            value = getattr(self, name)
            if value not in allowed:
                shown = value if not isinstance(value, str) or len(value) <= 60 else value[:57] + "..."
                raise ValueError(f"rules {name} must be one of {', '.join(allowed)}, got {shown!r}")

    @classmethod
    def paper(cls) -> "Rules":
        """SPEC 7: box contacts, one-sided, sequential, the leader exposed,
        avoidance of every body the query returns."""
        return cls("boxes", "one-sided", "sequential", "exposed", "bodies")

    @classmethod
    def parse(cls, text: "str | Rules") -> "Rules":
        """``default``, ``paper``, or ``field=value`` pairs joined by ``,``
        (e.g. ``contacts=boxes,update=sequential``; unnamed fields default;
        each field at most once). A :class:`Rules` value is itself."""
        if isinstance(text, Rules):
            return text
        if not isinstance(text, str):
            raise ValueError(f"rules must be a Rules value or its text, got {type(text).__name__}")
        text = text.strip()
        if text == "default":
            return cls()
        if text == "paper":
            return cls.paper()
        shown = text if len(text) <= 60 else text[:57] + "..."
        values = {}
        for part in text.split(","):
            name, sep, value = part.partition("=")
            name, value = name.strip(), value.strip()
            if not sep or name not in _FIELDS:
                raise ValueError(
                    f"cannot read rules {shown!r}: use default, paper, or field=value pairs of "
                    f"{', '.join(_FIELDS)} (e.g. contacts=boxes,update=sequential)"
                )
            if name in values:
                raise ValueError(f"rules {shown!r} give {name} twice")
            values[name] = value
        return cls(**values)

    @property
    def name(self) -> str:
        """``default``, ``paper``, or the fields that differ from the default."""
        if self == Rules():
            return "default"
        if self == Rules.paper():
            return "paper"
        base = Rules()
        return ",".join(f"{f}={getattr(self, f)}" for f in _FIELDS if getattr(self, f) != getattr(base, f))

    @property
    def record(self) -> str:
        """Every field spelled out (``contacts=spheres,...,avoidance=drones``):
        what a run records, so a record keeps its meaning when a default changes."""
        return ",".join(f"{f}={getattr(self, f)}" for f in _FIELDS)

    @classmethod
    def from_record(cls, value) -> "Rules":
        """The rule set a record names. One written before the avoidance
        field existed (no rule set, or a name such as ``default`` or
        ``paper``, or fields without ``avoidance``) ran with obstacles-only
        avoidance: read it so."""
        if value is None:
            return LEGACY_DEFAULT
        if isinstance(value, dict):  # Rules.as_dict()'s form
            unknown = sorted(set(map(str, value)) - set(_FIELDS) - {"name"})
            if unknown:  # a misspelt field would otherwise read as the default
                raise ValueError(f"a rules record has unknown fields {unknown}: the fields are {', '.join(_FIELDS)}")
            fields = {f: value[f] for f in _FIELDS if f in value}
            return cls(**{"avoidance": "obstacles", **fields})
        text = str(value).strip()
        rules = cls.parse(text)
        if "avoidance=" in text:
            return rules
        # named before the amendment; "paper" then had the boxes as built (boxes-stepped came later)
        contacts = "boxes" if rules.contacts == "boxes-stepped" else rules.contacts
        return dataclasses.replace(rules, avoidance="obstacles", contacts=contacts)

    @property
    def box_contacts(self) -> bool:
        """Contacts by broadphase boxes (``boxes`` or ``boxes-stepped``)."""
        return self.contacts != "spheres"

    @property
    def static_growth(self) -> float:
        """How much larger than built the static bodies' boxes are: the contact
        threshold once the world has been stepped, else 0."""
        return CONTACT_THRESHOLD if self.contacts == "boxes-stepped" else 0.0

    def with_update(self, update: str) -> "Rules":
        return dataclasses.replace(self, update=update)

    def as_dict(self) -> dict:
        """The record's form: the name and every field (read back by :meth:`from_record`)."""
        return {"name": self.name, **{f: getattr(self, f) for f in _FIELDS}}

    def grid_reach(self, max_radius: float, drone_radius: float) -> float:
        """How far from a drone an obstacle centre can matter to a contact:
        a box contact reaches the cube's corner (r * sqrt 3, the cube grown
        by :attr:`static_growth`)."""
        if self.box_contacts:
            return (max_radius + self.static_growth) * math.sqrt(3.0) + QUERY_HALF
        return max_radius + drone_radius


DEFAULT = Rules()
PAPER = Rules.paper()
#: The default rule set before SPEC 3.3's amendment (2026-12-20): avoidance of
#: obstacles only. Every result recorded before then ran under it.
LEGACY_DEFAULT = Rules(avoidance="obstacles")


def sphere_default(rules: Rules) -> bool:
    """Whether ``rules`` has SPEC 3's contacts and update (spheres, both
    removed, synchronous, leader protected), whatever its avoidance."""
    return dataclasses.replace(rules, avoidance=DEFAULT.avoidance) == DEFAULT


def check_rules(rules) -> Rules:
    """A :class:`Rules` value; its name (``"paper"``) is read by :meth:`Rules.parse`."""
    if isinstance(rules, str):
        return Rules.parse(rules)
    if not isinstance(rules, Rules):
        raise ValueError(
            f"rules must be a jaxflock.Rules (Rules(), Rules.paper(), Rules.parse(...)) or its name, "
            f"got {type(rules).__name__}"
        )
    return rules
