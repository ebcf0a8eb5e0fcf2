"""Geometry and scene nodes of the viser 3D view of the arm and its SEA linkage.

Frame (right-handed, metres, viser's +z up):

* The joint is at the origin; its axis is the world **+x** axis.
* ``phi = 0`` points straight **down** (-z), the arm hanging in the gravity direction: the
  gravity torque ``m_p g L_gp sin(phi)`` of Eq. (5) vanishes there.  ``phi > 0`` is a
  right-handed rotation about +x, i.e. the arm swings toward **+y**; the arm direction is
  ``u(phi) = (0, sin phi, -cos phi)``.
* The actuator's **base point** is fixed at ``d_1`` along the ``phi = 0`` direction,
  ``B = (0, 0, -d_1)``, and the **attachment** is at ``d_2`` along the arm, ``A = d_2 u(phi)``.
  The angle at the joint between them is ``phi``, so ``|A - B|`` is Eq. (8)'s ``L_s`` and at
  ``phi = 0`` the attachment lies between joint and base on one line (``L_s = |d_1 - d_2|``).
* The actuator is drawn in a plane parallel to the arm's, shifted by
  :attr:`LinkageLayout.plane_offset` along +x (base and attachment pins run along x), so it
  does not overlap the link; distances in that plane are those of Eqs. (7)-(8).

Along the actuator (local +z of the ``sea`` frame, from base to attachment): the motor sits
behind the base pivot, the ball screw runs from the pivot to ``nut_zero``, the **nut** is at
``nut_zero + y_m``, the **spring** runs from the nut to the output rod's end at
``L_s - rod_length`` and the rod ends at the attachment (``L_s``).  With
``nut_zero + rod_length + spring_free_length = sqrt(d_1^2 + d_2^2)`` the drawn spring length is
``spring_free_length - (y_m - Delta L_s)``: its compression is exactly the static deflection of
Eq. (10) (``F_s > 0`` compresses the spring and pushes the arm away from the base).

Every length comes from :func:`exoassist.model.numeric.geometry_function` (Eqs. 7, 8, 11);
nothing here re-derives ``L_s``.  This module knows nothing of sessions or the network: it
turns a state into poses (:func:`linkage_pose`) and applies them to nodes created once
(:class:`LinkageScene`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..model.numeric import geometry_function
from ..model.params import Parameters

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

#: Colour levels of the force / torque colormap (colours only change when a level is crossed).
COLOR_LEVELS = 32
#: Longest drawn F_s arrow, in force scales (the label always shows the exact value).
MAX_ARROW_SCALES = 3.0
#: Largest arc of the tau_h curved arrow [rad] (reached at one torque scale and above).
MAX_TORQUE_ARC = 1.75 * math.pi
#: Points on the tau_h arc.
ARC_POINTS = 25
#: Offset of the F_s arrow from the actuator axis along x, in units of max(d_1, d_2).
FORCE_SIDE = 0.15

# Colormap anchors (|value| / scale -> RGB), a blue-green-yellow-red ramp.
_CMAP = np.array(
    [
        [0.0, 40, 90, 200],
        [0.33, 30, 170, 120],
        [0.66, 240, 200, 40],
        [1.0, 220, 40, 30],
    ]
)


def colormap(fraction: float) -> tuple[int, int, int]:
    """RGB (0-255) for ``fraction`` = |value| / scale, clipped to [0, 1], in COLOR_LEVELS steps."""
    if not math.isfinite(fraction):
        fraction = 1.0
    f = min(max(fraction, 0.0), 1.0)
    f = round(f * (COLOR_LEVELS - 1)) / (COLOR_LEVELS - 1)
    rgb = [float(np.interp(f, _CMAP[:, 0], _CMAP[:, k])) for k in (1, 2, 3)]
    return (round(rgb[0]), round(rgb[1]), round(rgb[2]))


def rot_x(angle: float) -> Quat:
    """Unit quaternion (w, x, y, z) of a right-handed rotation by ``angle`` [rad] about +x."""
    return (math.cos(angle / 2.0), math.sin(angle / 2.0), 0.0, 0.0)


@dataclass(frozen=True)
class LinkageLayout:
    """Fixed drawing dimensions [m] and colour scales derived from the parameters.

    ``force_scale`` [N] is the SEA force that balances the largest gravity torque at the
    attachment (``m_p g L_gp / d_2``); ``torque_scale`` [N m] is ``m_p g L_gp``.  Both set the
    colormaps (red at one scale) and the arrow sizes (``arrow_per_newton`` m/N).
    """

    d_1: float
    d_2: float
    L_0: float  # sqrt(d_1^2 + d_2^2): actuator length where Delta L_s = 0 (Eq. 11)
    arm_length: float
    plane_offset: float
    rod_length: float
    spring_free_length: float
    nut_zero: float
    motor_length: float
    force_scale: float
    torque_scale: float
    arrow_per_newton: float
    torque_arc_radius: float

    @classmethod
    def from_params(cls, params: Parameters) -> LinkageLayout:
        d_1, d_2 = params.d_1, params.d_2
        L_0 = math.hypot(d_1, d_2)
        L_min = abs(d_1 - d_2) or 0.1 * min(d_1, d_2)
        spring = 0.45 * L_min
        rod = 0.2 * L_min
        torque_scale = max(params.m_p * params.g * params.L_gp, 1e-6)
        force_scale = torque_scale / d_2
        scale = max(d_1, d_2)
        return cls(
            d_1=d_1,
            d_2=d_2,
            L_0=L_0,
            arm_length=max(2.0 * params.L_gp, 1.2 * d_2),
            plane_offset=0.2 * scale,
            rod_length=rod,
            spring_free_length=spring,
            nut_zero=L_0 - rod - spring,
            motor_length=0.3 * scale,
            force_scale=force_scale,
            torque_scale=torque_scale,
            arrow_per_newton=0.5 * scale / force_scale,
            torque_arc_radius=0.25 * scale,
        )


@dataclass(frozen=True)
class LinkagePose:
    """Where everything is for one state; points in world coordinates [m] unless noted.

    ``joint``, ``base``, ``attachment`` are in the arm's plane (x = 0); the actuator nodes
    are drawn shifted by the layout's ``plane_offset`` along x.  ``nut``/``spring_length``/
    ``rod_end`` are distances [m] from the base along the actuator; ``deflection`` [m] is
    ``y_m - Delta L_s`` (spring compression, Eq. 10's static part).
    """

    phi: float
    y_m: float
    F_s: float
    tau_h: float
    L_s: float
    dL_s: float
    joint: Vec3
    base: Vec3
    attachment: Vec3
    direction: Vec3  # unit vector base -> attachment
    arm_wxyz: Quat
    sea_wxyz: Quat
    nut: float
    rod_end: float
    spring_length: float
    deflection: float
    arrow_length: float  # signed [m] along `direction`, clipped at MAX_ARROW_SCALES
    force_rgb: tuple[int, int, int]
    torque_arc: float  # signed [rad], positive = counter-clockwise about +x
    torque_rgb: tuple[int, int, int]


def linkage_pose(layout: LinkageLayout, params: Parameters, phi: float, y_m: float, F_s: float,
                 tau_h: float) -> LinkagePose:
    """The pose of every moving part for arm angle ``phi`` [rad], nut travel ``y_m`` [m],
    spring force ``F_s`` [N] and human torque ``tau_h`` [N m]."""
    vals = (phi, y_m, F_s, tau_h)
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"non-finite state for the 3D view: phi={phi}, y_m={y_m}, F_s={F_s}, tau_h={tau_h}")
    geo = geometry_function()(phi, params.vector())
    L_s, dL_s = float(geo[0]), float(geo[1])
    base = (0.0, 0.0, -layout.d_1)
    attachment = (0.0, layout.d_2 * math.sin(phi), -layout.d_2 * math.cos(phi))
    # Unit vector from base to attachment, scaled by Eq. (8)'s L_s.
    ey = (attachment[1] - base[1]) / L_s
    ez = (attachment[2] - base[2]) / L_s
    # rot_x(beta) maps local +z to (0, -sin beta, cos beta).
    beta = math.atan2(-ey, ez)
    nut = layout.nut_zero + y_m
    rod_end = L_s - layout.rod_length
    arrow = F_s * layout.arrow_per_newton
    max_arrow = MAX_ARROW_SCALES * layout.force_scale * layout.arrow_per_newton
    arc_fraction = min(abs(tau_h) / layout.torque_scale, 1.0)
    return LinkagePose(
        phi=phi,
        y_m=y_m,
        F_s=F_s,
        tau_h=tau_h,
        L_s=L_s,
        dL_s=dL_s,
        joint=(0.0, 0.0, 0.0),
        base=base,
        attachment=attachment,
        direction=(0.0, ey, ez),
        arm_wxyz=rot_x(phi),
        sea_wxyz=rot_x(beta),
        nut=nut,
        rod_end=rod_end,
        spring_length=rod_end - nut,
        deflection=y_m - dL_s,
        arrow_length=max(-max_arrow, min(max_arrow, arrow)),
        force_rgb=colormap(abs(F_s) / layout.force_scale),
        torque_arc=math.copysign(arc_fraction * MAX_TORQUE_ARC, tau_h),
        torque_rgb=colormap(abs(tau_h) / layout.torque_scale),
    )


def torque_arc_points(radius: float, arc: float, n: int = ARC_POINTS) -> NDArray[np.float64]:
    """(n, 3) points [m] of the tau_h arc in the arm frame: from the arm direction (-z),
    sweeping ``arc`` [rad] about +x (a tiny arc when tau_h ~ 0)."""
    sweep = arc if abs(arc) > 1e-3 else math.copysign(1e-3, arc if arc != 0 else 1.0)
    ang = np.linspace(0.0, sweep, n)
    # Rotating (0, 0, -r) by a about +x gives (0, r sin a, -r cos a).
    return np.stack([np.zeros(n), radius * np.sin(ang), -radius * np.cos(ang)], axis=1)


def _helix(turns: int = 7, points_per_turn: int = 16, radius: float = 1.0) -> NDArray[np.float32]:
    """Line segments (N, 2, 3) of a helix of unit height along +z and the given radius."""
    n = turns * points_per_turn + 1
    s = np.linspace(0.0, 1.0, n)
    a = 2 * math.pi * turns * s
    pts = np.stack([radius * np.cos(a), radius * np.sin(a), s], axis=1)
    return np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)


class LinkageScene:
    """The scene nodes of one view, created once on a viser ``SceneApi`` (server- or
    client-scoped) under ``root``; :meth:`update` only moves them.

    Per update: four poses (the arm's and the actuator's orientation, the carriage of nut and
    spring at ``nut_zero + y_m``, the output end at ``L_s``), the spring's axial scale, the two
    arrows' points and, only when a colour level is crossed, their colours.  The labels' text
    changes at most every ``label_period`` seconds.  Unchanged values are not re-sent (viser
    skips equal assignments).
    """

    def __init__(self, scene: Any, params: Parameters, root: str = "/exo", label_period: float = 0.1) -> None:
        self.params = params
        self.layout = lay = LinkageLayout.from_params(params)
        self.root = root
        self.label_period = label_period
        self._last_label = -math.inf
        self.pose: LinkagePose | None = None
        s = max(lay.d_1, lay.d_2)
        off = lay.plane_offset
        r = root
        grey, steel, dark = (150, 150, 160), (190, 190, 200), (70, 70, 80)
        self.nodes: dict[str, Any] = {}
        add = self.nodes.__setitem__

        # Fixed parts: joint axle, frame upright carrying the base pin, base pivot.
        add("frame", scene.add_frame(f"{r}", show_axes=False))
        add("axle", scene.add_cylinder(f"{r}/axle", radius=0.06 * s, height=3.2 * off, color=dark,
                                       wxyz=(math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0),
                                       position=(0.5 * off, 0.0, 0.0)))
        upright_h = lay.d_1 + 0.3 * s
        add("upright", scene.add_box(f"{r}/upright", dimensions=(0.1 * s, 0.15 * s, upright_h), color=grey,
                                     opacity=0.6, position=(2.0 * off, 0.0, 0.15 * s - upright_h / 2.0)))
        add("base_pin", scene.add_cylinder(f"{r}/base_pin", radius=0.04 * s, height=off, color=dark,
                                           wxyz=(math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0),
                                           position=(1.5 * off, 0.0, -lay.d_1)))
        add("base", scene.add_icosphere(f"{r}/base", radius=0.05 * s, color=(40, 40, 40),
                                        position=(off, 0.0, -lay.d_1)))
        add("base_label", scene.add_label(f"{r}/base/label", "base (d_1)", position=(0.0, 0.0, -0.08 * s),
                                          font_screen_scale=0.7))
        add("grid", scene.add_grid(f"{r}/grid", width=4 * s, height=4 * s, cell_size=0.1 * s,
                                   position=(0.0, 0.0, -lay.arm_length - 0.1 * s)))

        # The arm: rotates about +x by phi.
        add("arm", scene.add_frame(f"{r}/arm", show_axes=False, wxyz=rot_x(0.0)))
        add("link", scene.add_box(f"{r}/arm/link", dimensions=(0.08 * s, 0.12 * s, lay.arm_length), color=steel,
                                  position=(0.0, 0.0, -lay.arm_length / 2.0)))
        add("foot", scene.add_icosphere(f"{r}/arm/foot", radius=0.12 * s, color=steel,
                                        position=(0.0, 0.0, -lay.arm_length)))
        add("att_pin", scene.add_cylinder(f"{r}/arm/att_pin", radius=0.03 * s, height=off, color=dark,
                                          wxyz=(math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0),
                                          position=(off / 2.0, 0.0, -lay.d_2)))
        add("attachment", scene.add_icosphere(f"{r}/arm/attachment", radius=0.04 * s, color=(40, 40, 40),
                                              position=(off, 0.0, -lay.d_2)))
        arc = torque_arc_points(lay.torque_arc_radius, 0.0)
        add("torque_arc", scene.add_spline_catmull_rom(f"{r}/arm/torque_arc", arc, thickness=0.012 * s,
                                                        color=colormap(0.0), position=(-0.5 * off, 0.0, 0.0)))
        add("torque_head", scene.add_arrows(f"{r}/arm/torque_head", np.zeros((1, 2, 3), np.float32),
                                            colors=np.array(colormap(0.0), np.uint8), shaft_radius=0.004 * s,
                                            head_radius=0.03 * s, head_length=0.06 * s,
                                            position=(-0.5 * off, 0.0, 0.0)))
        add("torque_label", scene.add_label(f"{r}/torque_label", "tau_h", position=(-off, 0.0, 0.12 * s),
                                            font_screen_scale=0.8))

        # The SEA: local +z from the base pivot to the attachment.
        add("sea", scene.add_frame(f"{r}/sea", show_axes=False, position=(off, 0.0, -lay.d_1)))
        add("motor", scene.add_cylinder(f"{r}/sea/motor", radius=0.08 * s, height=lay.motor_length,
                                        color=(60, 90, 140), position=(0.0, 0.0, -lay.motor_length / 2.0)))
        add("screw", scene.add_cylinder(f"{r}/sea/screw", radius=0.015 * s, height=lay.nut_zero, color=dark,
                                        position=(0.0, 0.0, lay.nut_zero / 2.0)))
        # The carriage (nut + spring) slides with y_m; the output (rod, seat, F_s arrow) sits at L_s.
        add("carriage", scene.add_frame(f"{r}/sea/carriage", show_axes=False, position=(0.0, 0.0, lay.nut_zero)))
        add("nut", scene.add_box(f"{r}/sea/carriage/nut", dimensions=(0.12 * s, 0.12 * s, 0.05 * s),
                                 color=(200, 120, 40)))
        add("spring", scene.add_line_segments(f"{r}/sea/carriage/spring", _helix(radius=0.05 * s),
                                              colors=(40, 160, 60), thickness=0.008 * s,
                                              scale=(1.0, 1.0, lay.spring_free_length)))
        add("output", scene.add_frame(f"{r}/sea/output", show_axes=False, position=(0.0, 0.0, lay.L_0)))
        add("seat", scene.add_cylinder(f"{r}/sea/output/seat", radius=0.06 * s, height=0.01 * s, color=dark,
                                       position=(0.0, 0.0, -lay.rod_length)))
        add("rod", scene.add_cylinder(f"{r}/sea/output/rod", radius=0.02 * s, height=lay.rod_length, color=steel,
                                      position=(0.0, 0.0, -lay.rod_length / 2.0)))
        add("force", scene.add_arrows(f"{r}/sea/output/force", np.zeros((1, 2, 3), np.float32),
                                      colors=np.array(colormap(0.0), np.uint8), shaft_radius=0.012 * s,
                                      head_radius=0.03 * s, head_length=0.06 * s))
        add("force_label", scene.add_label(f"{r}/sea/output/force_label", "F_s",
                                           position=(FORCE_SIDE * s + 0.05 * s, 0.0, 0.0), font_screen_scale=0.8))

    def update(self, phi: float, y_m: float, F_s: float, tau_h: float, now: float | None = None) -> LinkagePose:
        """Move the nodes to the state (``now`` [s], any monotonic clock, paces the labels)."""
        p = linkage_pose(self.layout, self.params, phi, y_m, F_s, tau_h)
        lay, n = self.layout, self.nodes
        s = max(lay.d_1, lay.d_2)
        n["arm"].wxyz = p.arm_wxyz
        n["sea"].wxyz = p.sea_wxyz
        n["carriage"].position = (0.0, 0.0, p.nut)
        n["spring"].scale = (1.0, 1.0, p.spring_length)
        n["output"].position = (0.0, 0.0, p.L_s)
        # The F_s arrow starts at the attachment and runs beside the actuator (further out along x).
        side = FORCE_SIDE * s
        n["force"].points = np.array([[[side, 0.0, 0.0], [side, 0.0, p.arrow_length]]], np.float32)
        n["force"].colors = np.array(p.force_rgb, np.uint8)
        arc = torque_arc_points(lay.torque_arc_radius, p.torque_arc)
        n["torque_arc"].points = arc.astype(np.float32)
        n["torque_arc"].color = p.torque_rgb
        tangent = arc[-1] - arc[-2]
        tangent *= 0.06 * s / max(float(np.linalg.norm(tangent)), 1e-12)
        n["torque_head"].points = np.stack([arc[-1] - tangent, arc[-1]])[None].astype(np.float32)
        n["torque_head"].colors = np.array(p.torque_rgb, np.uint8)
        t = now if now is not None else -math.inf
        if now is None or t - self._last_label >= self.label_period:
            self._last_label = t
            n["force_label"].text = f"F_s = {F_s:.1f} N"
            n["torque_label"].text = f"tau_h = {tau_h:.2f} N m"
        self.pose = p
        return p

    def remove(self) -> None:
        """Remove every node of this view (the root removal cascades to its children)."""
        self.nodes["frame"].remove()
