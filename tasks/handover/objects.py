"""The objects handed over: the training hammer and the OOD cylinder, hollow cylinder and wrench.

Every object is elongated along its local z axis and is laid on the table with that axis along the
world y axis (the line between the arms), so both grippers, which close along the world x axis, can
hold it side by side: the giver near its giver-side end, the receiver near its receiver-side end.

* ``hammer``: robosuite's :class:`HammerObject` (wooden handle, metal head on the giver's end),
  handle length fixed to 0.24 m, radius 0.018 m, the head's size drawn once from a fixed generator (the
  same hammer in every episode).
* ``cylinder``: a solid cylinder, radius 0.02 m, length 0.24 m.
* ``hollow_cylinder``: robosuite's :class:`HollowCylinderObject` (a tube of 12 box staves), outer
  radius 0.026 m, wall 0.008 m, length 0.24 m.
* ``wrench``: a ratcheting wrench built from primitives (robosuite has none): a flat box handle
  (0.028 × 0.024 × 0.22 m), a ratchet head at the receiver's end (a disc of radius 0.026 m with the
  ratchet hub on top) and an open-end jaw of two prongs at the giver's end. It is a coarse but
  faithful silhouette; its proportions are thicker than a real wrench so a parallel gripper can
  close on it from above.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OBJECT_TYPES = ("hammer", "cylinder", "hollow_cylinder", "wrench")


@dataclass(frozen=True)
class ObjectSpec:
    """What the graph and the expert know of an object.

    Attributes:
        kind: one of :data:`OBJECT_TYPES`.
        grasp_offsets: ``(2, 3)`` grasp point of the giver and of the receiver relative to the
            object's origin, in the world frame when the object lies as placed (along y).
        rest_height: height of the origin above the table when the object lies on it.
        half_length: half the object's extent along its long axis.
    """

    kind: str
    grasp_offsets: tuple[tuple[float, float, float], tuple[float, float, float]]
    rest_height: float
    half_length: float


SPECS = {
    "hammer": ObjectSpec("hammer", ((0.0, -0.05, 0.0), (0.0, 0.07, 0.0)), 0.019, 0.12),
    "cylinder": ObjectSpec("cylinder", ((0.0, -0.06, 0.0), (0.0, 0.07, 0.0)), 0.02, 0.12),
    "hollow_cylinder": ObjectSpec("hollow_cylinder", ((0.0, -0.06, 0.0), (0.0, 0.07, 0.0)), 0.025, 0.12),
    "wrench": ObjectSpec("wrench", ((0.0, -0.05, 0.0), (0.0, 0.06, 0.0)), 0.012, 0.16),
}


def object_spec(kind: str) -> ObjectSpec:
    """The :class:`ObjectSpec` of ``kind`` (a clear error for an unknown kind)."""
    if kind not in SPECS:
        raise ValueError(f"unknown object type {kind!r}: choose one of {', '.join(OBJECT_TYPES)}")
    return SPECS[kind]


def make_object(kind: str, name: str = "handover_object"):
    """The robosuite model of ``kind`` (a free-jointed object; imports robosuite)."""
    object_spec(kind)
    if kind == "hammer":
        from robosuite.models.objects import HammerObject

        return HammerObject(name=name, handle_length=0.24, handle_radius=0.018, handle_density=150,
                            handle_friction=2.0, head_density_ratio=1.0, use_texture=False,
                            rgba_handle=(0.65, 0.45, 0.25, 1), rng=np.random.default_rng(0))  # fixed head size
    if kind == "cylinder":
        from robosuite.models.objects import CylinderObject

        return CylinderObject(name=name, size=(0.02, 0.12), rgba=(0.2, 0.5, 0.8, 1), density=300,
                              friction=(2.0, 0.005, 0.0001))
    if kind == "hollow_cylinder":
        from robosuite.models.objects import HollowCylinderObject

        return HollowCylinderObject(name=name, outer_radius=0.026, inner_radius=0.018, height=0.12, ngeoms=12,
                                    rgba=(0.3, 0.7, 0.4, 1), density=300, friction=(2.0, 0.005, 0.0001))
    return _wrench(name)


def _wrench(name: str):
    from robosuite.models.objects import CompositeObject

    hx, hy, hz = 0.014, 0.012, 0.11  # handle half sizes: width (x), thickness (y, vertical on the table), length
    to_y = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)  # a cylinder's axis from local z to local y
    ident = (1.0, 0.0, 0.0, 0.0)
    parts = [  # (type, location, quat, size, name)
        ("box", (0, 0, 0), ident, (hx, hy, hz), "handle"),
        ("cylinder", (0, 0, hz + 0.018), to_y, (0.026, hy), "ratchet_head"),
        ("cylinder", (0, 0.004, hz + 0.018), to_y, (0.010, hy + 0.004), "ratchet_hub"),
        ("box", (0, 0, -hz - 0.008), ident, (0.022, hy, 0.010), "jaw_base"),
        ("box", (0.016, 0, -hz - 0.034), ident, (0.006, hy, 0.018), "jaw_prong_a"),
        ("box", (-0.016, 0, -hz - 0.034), ident, (0.006, hy, 0.018), "jaw_prong_b"),
    ]
    return CompositeObject(
        name=name,
        total_size=(0.026, hy + 0.004, hz + 0.052),
        geom_types=[p[0] for p in parts],
        geom_locations=[p[1] for p in parts],
        geom_quats=[p[2] for p in parts],
        geom_sizes=[p[3] for p in parts],
        geom_names=[p[4] for p in parts],
        geom_rgbas=[(0.6, 0.6, 0.65, 1)] * len(parts),
        geom_frictions=[(2.0, 0.005, 0.0001)] * len(parts),
        density=1500,
        locations_relative_to_center=True,
    )
