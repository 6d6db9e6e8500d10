"""Normal deviations of the true flank from the nominal flank: form error, wear and pits.

Every term is a smooth (pits: C1) function of the normalized flank coordinates (face: toe
-1 .. heel +1, profile: root -1 .. tip +1; profile 0 is taken as the pitch line) returning the
displacement d along the nominal unit normal, in mm (d > 0: material beyond nominal, d < 0:
material removed), and its partial derivatives ``(d, dd/dface, dd/dprofile)``, all broadcast
to one shape.

- :class:`FormError`: the five usual terms as polynomials (pressure angle, spiral angle,
  profile crowning, lengthwise crowning, twist), each given by its value in mm at the edge of
  the flank; crowning terms have zero mean over the flank.
- :class:`Wear`: material removed along the contact pattern, a band of half-width ``width``
  around the pattern's diagonal ``profile = centre + slope * face``, with a flat-topped
  (super-Gaussian, order 4) cross-section, faded at toe and heel (same form along the face), and
  scaled by the sliding factor ``rolling + (1 - rolling) * profile**2`` (least at the pitch line,
  sliding grows away from it). Depth grows with running distance (see :meth:`Wear.at_km`); the
  worn area grows with it as more of the band's sloping edge passes the label threshold.
- :class:`Pits`: small craters ``-depth * (1 - rho**2)**2`` for ``rho < 1``, rho the elliptic
  distance in (face, profile) with radii ``radius_face``, ``radius_profile`` (C1-smooth rim).

:class:`Deviation` sums the terms; its ``depth`` is the wear and pit part only (the ground truth
of the wear label), its ``evaluate`` the full displacement.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

Triple = tuple[np.ndarray, np.ndarray, np.ndarray]

WEAR_THRESHOLD = 1e-3
"""Wear label threshold, mm: a point is worn where wear + pit depth is deeper than 1 µm."""

REF_KM = 2000.0
"""Running distance, km, at which :meth:`Wear.at_km` takes its reference depth."""


def _zeros(face: np.ndarray, profile: np.ndarray) -> Triple:
    z = np.zeros(np.broadcast_shapes(np.shape(face), np.shape(profile)))
    return z, z.copy(), z.copy()


@dataclass(frozen=True)
class FormError:
    """Form error, mm at the flank edge: pressure angle (along profile), spiral angle (along
    face), profile and lengthwise crowning (centre minus edge), twist (at the corners)."""

    pressure: float = 0.0
    spiral: float = 0.0
    profile_crowning: float = 0.0
    lengthwise_crowning: float = 0.0
    twist: float = 0.0

    def evaluate(self, face: np.ndarray, profile: np.ndarray) -> Triple:
        f = np.asarray(face, dtype=float)
        p = np.asarray(profile, dtype=float)
        d = (
            self.pressure * p
            + self.spiral * f
            + self.profile_crowning * (1.0 / 3.0 - p * p)
            + self.lengthwise_crowning * (1.0 / 3.0 - f * f)
            + self.twist * f * p
        )
        d_f = self.spiral - 2.0 * self.lengthwise_crowning * f + self.twist * p
        d_p = self.pressure - 2.0 * self.profile_crowning * p + self.twist * f
        return np.broadcast_arrays(d, d_f, d_p)  # type: ignore[return-value]


@dataclass(frozen=True)
class Wear:
    """Wear band along the contact pattern; ``depth`` mm (> 0, the removed material at full
    sliding on the band's axis), band geometry in normalized (face, profile) units."""

    depth: float = 0.0
    width: float = 0.262
    centre: float = 0.0
    slope: float = 0.35
    face_centre: float = 0.0
    face_half_length: float = 0.8
    rolling: float = 0.7

    @classmethod
    def at_km(cls, km: float, centre: float = 0.0, slope: float = 0.35) -> Wear:
        """Wear after ``km`` of running: ``depth`` = 8 µm·(km/2000)^0.75, band geometry fixed.

        Calibrated so the area deeper than 1 µm is about 36 % of the (face, profile) square at
        2000 km and 40 % at 5000 km (the source paper: 36.9 % and 40.1 %), peaks about 5.6 and
        11 µm.
        """
        depth = 8e-3 * (km / REF_KM) ** 0.75 if km > 0.0 else 0.0
        return cls(depth=depth, centre=centre, slope=slope)

    def evaluate(self, face: np.ndarray, profile: np.ndarray) -> Triple:
        f = np.asarray(face, dtype=float)
        p = np.asarray(profile, dtype=float)
        if self.depth == 0.0:
            return _zeros(f, p)
        norm = np.hypot(1.0, self.slope)
        s = (p - self.centre - self.slope * f) / (norm * self.width)
        band = np.exp(-0.5 * s**4)
        band_s = -2.0 * s**3 * band
        u = (f - self.face_centre) / self.face_half_length
        ends = np.exp(-0.5 * u**4)
        ends_u = -2.0 * u**3 * ends
        slide = self.rolling + (1.0 - self.rolling) * p * p
        slide_p = 2.0 * (1.0 - self.rolling) * p
        d = -self.depth * band * ends * slide
        ds_df = -self.slope / (norm * self.width)
        ds_dp = 1.0 / (norm * self.width)
        d_f = -self.depth * slide * (band_s * ds_df * ends + band * ends_u / self.face_half_length)
        d_p = -self.depth * ends * (band_s * ds_dp * slide + band * slide_p)
        return np.broadcast_arrays(d, d_f, d_p)  # type: ignore[return-value]


@dataclass(frozen=True)
class Pits:
    """Craters at (face, profile) centres; ``depth`` mm (> 0), radii in normalized units."""

    face: tuple[float, ...] = ()
    profile: tuple[float, ...] = ()
    depth: tuple[float, ...] = ()
    radius_face: float = 0.2
    radius_profile: float = 0.12

    def evaluate(self, face: np.ndarray, profile: np.ndarray) -> Triple:
        f = np.asarray(face, dtype=float)
        p = np.asarray(profile, dtype=float)
        d, d_f, d_p = _zeros(f, p)
        for fc, pc, depth in zip(self.face, self.profile, self.depth, strict=True):
            xf = (f - fc) / self.radius_face
            xp = (p - pc) / self.radius_profile
            rho2 = xf * xf + xp * xp
            inside = rho2 < 1.0
            one = np.where(inside, 1.0 - rho2, 0.0)
            d = d - depth * one * one
            # d/drho2 of -depth*(1-rho2)^2 is 2*depth*(1-rho2)
            g = 2.0 * depth * one
            d_f = d_f + g * 2.0 * xf / self.radius_face
            d_p = d_p + g * 2.0 * xp / self.radius_profile
        return d, d_f, d_p


@dataclass(frozen=True)
class Deviation:
    """Total normal displacement of the true flank: form error + wear + pits, mm."""

    form: FormError = field(default_factory=FormError)
    wear: Wear = field(default_factory=Wear)
    pits: Pits = field(default_factory=Pits)

    def evaluate(self, face: np.ndarray, profile: np.ndarray) -> Triple:
        """``(d, dd/dface, dd/dprofile)``, mm."""
        terms = [t.evaluate(face, profile) for t in (self.form, self.wear, self.pits)]
        return tuple(sum(t[i] for t in terms) for i in range(3))  # type: ignore[return-value]

    def depth(self, face: np.ndarray, profile: np.ndarray) -> np.ndarray:
        """Wear + pit displacement, mm (<= 0): the ground truth of wear."""
        return self.wear.evaluate(face, profile)[0] + self.pits.evaluate(face, profile)[0]

    def label(self, face: np.ndarray, profile: np.ndarray) -> np.ndarray:
        """True where the flank is worn: wear + pit depth deeper than :data:`WEAR_THRESHOLD`."""
        return self.depth(face, profile) < -WEAR_THRESHOLD
