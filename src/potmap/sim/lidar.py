"""A 2-D LIDAR model that produces :class:`potmap.data.Scan` objects from a simulated world."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .._validation import check_int, check_positive, check_random_state
from ..data.scan import Scan
from ..errors import ValidationError
from ._geometry import TAU, point_in_polygon, poly_segments
from .world import DEFAULT_SCAN_HEIGHT

if TYPE_CHECKING:  # pragma: no cover
    from .world import World

__all__ = ["Lidar"]


@dataclass(frozen=True)
class Lidar:
    """A planar scanning range finder.

    Parameters
    ----------
    n_beams : int
        Beams per scan, >= 1.
    fov : float
        Field of view in radians, in (0, 2 pi]. A full circle spaces the beams ``2 pi / n``
        apart starting at ``-pi``; a smaller field spans ``[-fov/2, fov/2]`` end to end.
    max_range : float
        Maximum range in metres, > 0. A beam with no return reports exactly ``max_range``.
    range_noise_std : float
        Standard deviation of Gaussian range noise (m), >= 0. A noisy return stays in
        ``(0, max_range)``: noise never makes a range negative or turns a hit into no return.
    dropout_prob : float
        Probability in [0, 1] that a beam gives no return at all (range ``max_range``).
    mount_offset : (x, y, yaw)
        Sensor pose in the vehicle frame (metres, radians).
    height : float
        Height of the scan plane above the ground (m): polygons no taller are not seen.

    Examples
    --------
    >>> from potmap.sim import World
    >>> w = World([[[-5, -5], [5, -5], [5, 5], [-5, 5]]], bounds=(-6, -6, 6, 6))
    >>> s = Lidar(n_beams=4, max_range=20.0, range_noise_std=0.0).scan(w, (0.0, 0.0, 0.0))
    >>> s.ranges.tolist()
    [5.0, 5.0, 5.0, 5.0]
    >>> noisy = Lidar(n_beams=4, max_range=20.0).scan(w, (0.0, 0.0, 0.0), rng=0)
    >>> bool(abs(noisy.ranges - 5.0).max() < 0.1)
    True
    """

    n_beams: int = 360
    fov: float = TAU
    max_range: float = 50.0
    range_noise_std: float = 0.01
    dropout_prob: float = 0.0
    mount_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    height: float = DEFAULT_SCAN_HEIGHT

    def __post_init__(self) -> None:
        object.__setattr__(self, "n_beams", check_int("n_beams", self.n_beams, minimum=1))
        fov = check_positive("fov", self.fov)
        if fov > TAU + 1e-12:
            raise ValidationError(f"fov must be in (0, 2*pi] radians, got {self.fov!r}")
        object.__setattr__(self, "fov", min(fov, TAU))
        object.__setattr__(self, "max_range", check_positive("max_range", self.max_range))
        object.__setattr__(self, "range_noise_std",
                           check_positive("range_noise_std", self.range_noise_std, strict=False))
        try:
            dp = float(self.dropout_prob)
        except (TypeError, ValueError):
            raise ValidationError(f"dropout_prob must be a number, got {self.dropout_prob!r}"
                                  ) from None
        if not 0.0 <= dp <= 1.0:
            raise ValidationError(f"dropout_prob must be in [0, 1], got {self.dropout_prob!r}")
        object.__setattr__(self, "dropout_prob", dp)
        try:
            mo = tuple(float(v) for v in self.mount_offset)
        except (TypeError, ValueError):
            raise ValidationError(
                f"mount_offset must be (x, y, yaw), got {self.mount_offset!r}") from None
        if len(mo) != 3 or not np.isfinite(mo).all():
            raise ValidationError(f"mount_offset must be 3 finite numbers (x, y, yaw), got "
                                  f"{self.mount_offset!r}")
        object.__setattr__(self, "mount_offset", mo)
        object.__setattr__(self, "height", check_positive("height", self.height, strict=False))

    @property
    def angles(self) -> np.ndarray:
        """Beam angles relative to the sensor heading, ``(n_beams,)``."""
        n = self.n_beams
        if self.fov >= TAU - 1e-12:
            return -np.pi + TAU * np.arange(n) / n
        if n == 1:
            return np.zeros(1)
        return np.linspace(-0.5 * self.fov, 0.5 * self.fov, n)

    def sensor_pose(self, pose) -> np.ndarray:
        """The sensor's world pose for a vehicle at ``pose = (x, y, yaw)``."""
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ValidationError(f"pose must be 3 finite numbers (x, y, yaw), got {pose!r}")
        mx, my, myaw = self.mount_offset
        c, s = np.cos(p[2]), np.sin(p[2])
        yaw = (p[2] + myaw + np.pi) % TAU - np.pi
        return np.array([p[0] + c * mx - s * my, p[1] + s * mx + c * my, yaw])

    def true_ranges(self, world: World, pose, t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free ranges of the beams at vehicle ``pose`` and time ``t``: ``(sensor_pose,
        ranges)``."""
        sp = self.sensor_pose(pose)
        extra = []
        for a in world.agents:
            if a.height <= self.height:
                continue
            ap = a.pose(t)
            if np.hypot(ap[0] - sp[0], ap[1] - sp[1]) > self.max_range + a.radius:
                continue
            poly = a.polygon(t)
            if point_in_polygon(sp[None, :2], poly)[0]:
                continue  # the sensor cannot be inside another vehicle: ignore the overlap
            extra.append(poly_segments(poly))
        extra_seg = np.vstack(extra) if extra else None
        rc = world.caster(self.height)
        r = rc.cast(sp[:2], self.angles + sp[2], self.max_range, extra_segments=extra_seg)
        return sp, r

    def scan(self, world: World, pose, t: float = 0.0, rng=None) -> Scan:
        """One scan of ``world`` from a vehicle at ``pose = (x, y, yaw)`` at time ``t``.

        Parameters
        ----------
        world : World
        pose : (x, y, yaw)
            Vehicle pose; the sensor sits at ``mount_offset`` from it.
        t : float
            Time (s): moving agents are where they are at ``t``; stored as ``Scan.time``.
        rng : None, int or numpy Generator
            Source of range noise and dropouts.

        Returns
        -------
        Scan
            With ``pose`` the sensor's world pose.
        """
        t = float(t)
        if not np.isfinite(t):
            raise ValidationError(f"t must be finite, got {t!r}")
        sp, r = self.true_ranges(world, pose, t)
        hit = r < self.max_range
        gen = check_random_state(rng)
        if self.range_noise_std > 0:
            noisy = r + gen.normal(0.0, self.range_noise_std, size=r.shape)
            hi = np.nextafter(self.max_range, 0.0)
            lo = np.minimum(r, 1e-6)
            r = np.where(hit, np.clip(noisy, lo, hi), self.max_range)
        if self.dropout_prob > 0:
            r = np.where(gen.random(r.shape) < self.dropout_prob, self.max_range, r)
        return Scan(sp, self.angles, r, self.max_range, t)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["mount_offset"] = list(self.mount_offset)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Lidar:
        return cls(**{k: (tuple(v) if k == "mount_offset" else v) for k, v in d.items()})
