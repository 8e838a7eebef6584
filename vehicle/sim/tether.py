"""The simulated tether: where it wraps around obstacles (the contact stack of
:class:`planner.tether.TetherModel`: in 2-D the obstacle corners the taut string wraps),
how long it is taut in 3-D, and how it stops the vehicle at its maximum length."""

from __future__ import annotations

import math

import numpy as np

from planner.scene import Scene
from planner.tether import TetherModel

from ..frames import ned_to_enu

__all__ = ["SimTether"]


class SimTether:
    """The tether of a scene, anchored where the scene says, with the vehicle in
    ``cell`` at the start.

    Positions are local NED metres relative to ``home_enu`` (map ENU of the local
    origin, on the ground), as the vehicle keeps them.
    """

    def __init__(self, scene: Scene, home_enu, cell):
        t = scene.tether
        self.scene = scene
        self.home_enu = tuple(home_enu)
        self.model = TetherModel.for_scene(scene)
        self.stack = self.model.replay([tuple(cell)], t.contacts).stack
        #: Whether the tether is at its maximum length and holding the vehicle.
        self.at_limit = False

    @property
    def max_length(self) -> float:
        return self.model.max_length

    def contacts(self) -> int:
        """How many contact points the tether has (in 2-D: obstacle corners it wraps)."""
        return self.model.contacts(self.stack)

    def moved(self, previous, cell) -> None:
        """The vehicle went from cell ``previous`` to ``cell`` (both free)."""
        self.stack = self.model.step(self.stack, self.model.index(previous), self.model.index(cell))

    def points(self) -> np.ndarray:
        """Anchor and contact points, map ENU metres (in the map's dimensions)."""
        return self.scene.cell_to_world(self.model.points(self.stack))

    def geometry(self, p_ned):
        """The taut tether to a vehicle at ``p_ned``, unfolded into a plane.

        Returns ``(fixed, rel, dz)``: ``fixed`` is the length from the anchor to the last
        contact point, ``rel`` the vehicle's offset from that point (in the map's
        dimensions) and ``dz`` the height that is not in ``rel``. In a 3-D scene the
        points are 3-D and ``dz`` is 0. A 2-D scene's blocked cells are walls from the
        floor up and the anchor stands on the floor (home's height), so the tether
        bends around vertical edges: unfolded, it is a straight line whose length is
        ``hypot(fixed + |rel|, dz)``, with ``dz`` the vehicle's height above the anchor.
        """
        nd = self.scene.ndim
        pts = self.points()
        enu = ned_to_enu(p_ned, self.home_enu)
        fixed = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0
        rel = enu[:nd] - pts[-1]
        dz = float(enu[2] - self.home_enu[2]) if nd == 2 else 0.0
        return fixed, rel, dz

    def length(self, p_ned) -> float:
        """Taut tether length, metres: anchor -> contact points -> vehicle, in 3-D."""
        fixed, rel, dz = self.geometry(p_ned)
        return math.hypot(fixed + float(np.linalg.norm(rel)), dz)

    def limit(self, new_ned: np.ndarray, pos_ned: np.ndarray, vel_ned: np.ndarray):
        """Clamp a proposed position to the tether's reach, as a real tether stops the
        vehicle: where the taut length (height included) would exceed ``max_length``,
        the vehicle stops at ``max_length``, keeping the height it is at while the
        tether allows (PX4 holds altitude; the tether limits how far out it gets), else
        straight above (or below) the last contact point. The velocity that would
        lengthen the tether is removed.

        Returns ``(position, velocity, reached)``, NED; ``reached`` is true when the
        tether has just come to its limit (the vehicle warns once).
        """
        max_len = self.model.max_length
        fixed, rel, dz = self.geometry(new_ned)
        r = float(np.linalg.norm(rel))
        length = math.hypot(fixed + r, dz)
        if length <= max_len:
            if self.at_limit and length < max_len - 0.05:
                self.at_limit = False
            return new_ned, vel_ned, False
        reached = not self.at_limit
        self.at_limit = True
        if fixed >= max_len:  # wrapped to its full length already: it holds the vehicle where it is
            return pos_ned.copy(), np.zeros(3), reached
        nd = self.scene.ndim
        unit = rel / r if r > 1e-9 else np.zeros(nd)  # outward, away from the contact point
        up = 0.0  # +1 / -1 when the height is clamped too (up / down lengthens the tether)
        if dz * dz < max_len**2 - fixed**2:  # out as far as the tether reaches at this height
            s_new, dz_new = math.sqrt(max_len**2 - dz * dz), dz
        else:  # not even straight above the contact point at this height: lower (or raise) it
            s_new, dz_new = fixed, math.copysign(math.sqrt(max_len**2 - fixed**2), dz)
            up = math.copysign(1.0, dz)
        enu = ned_to_enu(new_ned, self.home_enu)
        enu[:nd] = self.points()[-1] + unit * (s_new - fixed)
        if nd == 2:
            enu[2] = self.home_enu[2] + dz_new
        v_enu = np.array([vel_ned[1], vel_ned[0], -vel_ned[2]])
        h = float(v_enu[:nd] @ unit)
        if h > 0:
            v_enu[:nd] -= h * unit
        if up and v_enu[2] * up > 0:
            v_enu[2] = 0.0
        d = enu - np.asarray(self.home_enu)
        return np.array([d[1], d[0], -d[2]]), np.array([v_enu[1], v_enu[0], -v_enu[2]]), reached
