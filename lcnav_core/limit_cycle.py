"""The elliptic limit-cycle vector field of SPEC §3.8-3.9 and its derivatives.

In the ellipse's principal frame, with `m = +1` clockwise and `-1` counter-clockwise and
`g = 1 - x^2/A^2 - y^2/B^2`:

    x' =  m (A/B) y + mu x g          (form "elliptic", the default)
    y' = -m (B/A) x + mu y g

With V = x^2/A^2 + y^2/B^2 this gives V' = 2 mu g V exactly, so the ellipse g = 0 is an
invariant set (the field is tangent to it) that attracts every trajectory but the centre.

SPEC §3.8 writes the rotation term as `m y`, `-m x` (form "paper", eqs 7-8 as printed). That
is only tangent to circles: on the ellipse it gives V' = 2 m x y (1/A^2 - 1/B^2), so for
A != B the printed field's closed orbit dips inside the ellipse in two quadrants, and the
robot following it can cut into the obstacle (seen on the default scenario). The printed form
stays available (`NavigatorParams.cycle_field = "paper"`) for comparison; both coincide for
circles. World-frame quantities are rotated by R(Omega). Every function broadcasts over
leading axes.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from lcnav_core.geometry import OMEGA, from_principal, to_principal

FloatArray = NDArray[np.float64]
FIELD_FORMS = ("elliptic", "paper")


def _rotation_gains(ellipses: FloatArray, form: str) -> tuple[FloatArray, FloatArray]:
    """(kx, ky) of the rotation term (m kx y, -m ky x)."""
    a, b = ellipses[..., 2], ellipses[..., 3]
    if form == "paper":
        one = np.ones_like(a)
        return one, one
    return a / b, b / a


def _principal_terms(points: FloatArray, centre_tilt: FloatArray, axis_a: FloatArray,
                     axis_b: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    ps = to_principal(points, centre_tilt)
    x, y = ps[..., 0], ps[..., 1]
    g = 1.0 - (x / axis_a) ** 2 - (y / axis_b) ** 2
    return x, y, g


def field(points: FloatArray, ellipses: FloatArray, direction: FloatArray | float,
          mu: float = 1.0, form: str = "elliptic") -> FloatArray:
    """World-frame field (..., 2) at points (..., 2) for limit-cycle ellipses (..., 5)."""
    m = np.asarray(direction, dtype=np.float64)
    kx, ky = _rotation_gains(ellipses, form)
    x, y, g = _principal_terms(points, ellipses, ellipses[..., 2], ellipses[..., 3])
    fs = np.stack([m * kx * y + mu * x * g, -m * ky * x + mu * y * g], axis=-1)
    return from_principal(fs, ellipses)


def field_jacobian(points: FloatArray, ellipses: FloatArray, direction: FloatArray | float,
                   mu: float = 1.0, form: str = "elliptic") -> FloatArray:
    """World-frame Jacobian (..., 2, 2) of `field`: J[i, j] = d f_i / d p_j."""
    m = np.asarray(direction, dtype=np.float64)
    kx, ky = _rotation_gains(ellipses, form)
    a, b = ellipses[..., 2], ellipses[..., 3]
    x, y, g = _principal_terms(points, ellipses, a, b)
    gx, gy = -2.0 * x / a**2, -2.0 * y / b**2
    js = np.stack([
        np.stack([mu * (g + x * gx), m * kx + mu * x * gy], axis=-1),
        np.stack([-m * ky + mu * y * gx, mu * (g + y * gy)], axis=-1),
    ], axis=-2)
    c, s = np.cos(ellipses[..., OMEGA]), np.sin(ellipses[..., OMEGA])
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return np.asarray(rot @ js @ np.swapaxes(rot, -1, -2), dtype=np.float64)


def field_axis_rate(points: FloatArray, ellipses: FloatArray, axis_rate_m_s: FloatArray | float,
                    direction: FloatArray | float, mu: float = 1.0,
                    form: str = "elliptic") -> FloatArray:
    """World-frame d f / d t (..., 2) when both semi-axes grow at `axis_rate_m_s`.

    dg/dt = (2 x^2/A^3 + 2 y^2/B^3) rate; in the elliptic form the rotation gains change too:
    d(A/B)/dt = rate (B - A)/B^2 and d(B/A)/dt = rate (A - B)/A^2.
    """
    a, b = ellipses[..., 2], ellipses[..., 3]
    rate = np.asarray(axis_rate_m_s, dtype=np.float64)
    m = np.asarray(direction, dtype=np.float64)
    x, y, _ = _principal_terms(points, ellipses, a, b)
    dg_dt = (2.0 * x**2 / a**3 + 2.0 * y**2 / b**3) * rate
    dfx, dfy = mu * x * dg_dt, mu * y * dg_dt
    if form != "paper":
        dfx = dfx + m * y * rate * (b - a) / b**2
        dfy = dfy - m * x * rate * (a - b) / a**2
    return from_principal(np.stack([dfx, dfy], axis=-1), ellipses)


def heading_rate(f: FloatArray, df_dt: FloatArray) -> FloatArray:
    """d/dt atan2(f_y, f_x) given f (..., 2) and its total time derivative (..., 2)."""
    n2 = f[..., 0] ** 2 + f[..., 1] ** 2
    safe = np.where(n2 > 0.0, n2, 1.0)
    return np.where(n2 > 0.0, (f[..., 0] * df_dt[..., 1] - f[..., 1] * df_dt[..., 0]) / safe, 0.0)


def desired_heading_and_rate(points: FloatArray, velocity: FloatArray, ellipses: FloatArray,
                             direction: FloatArray | float, mu: float,
                             axis_rate_m_s: FloatArray | float,
                             centre_velocity: FloatArray | None = None,
                             form: str = "elliptic") -> tuple[FloatArray, FloatArray]:
    """theta_d (eq 12) and its analytic time derivative (SPEC §3.9).

    `velocity` (..., 2) is the robot's world velocity from the last applied command;
    `centre_velocity` (..., 2), when given, is the ellipse's own motion (a moving obstacle):
    the field depends on p - c, so the relative velocity drives theta_d.
    """
    f = field(points, ellipses, direction, mu, form)
    jac = field_jacobian(points, ellipses, direction, mu, form)
    rel = velocity if centre_velocity is None else velocity - centre_velocity
    df_dt = np.einsum("...ij,...j->...i", jac, rel) + field_axis_rate(
        points, ellipses, axis_rate_m_s, direction, mu, form)
    return np.arctan2(f[..., 1], f[..., 0]), heading_rate(f, df_dt)


def planned_track(start: FloatArray, ellipse: FloatArray, direction: float, mu: float = 1.0,
                  speed_m_s: float = 1.0, dt_s: float = 0.05, duration_s: float = 20.0,
                  form: str = "elliptic") -> FloatArray:
    """The field integrated from `start` (2,) at constant speed: the limit-cycle "planned
    track" the paper draws when an obstacle starts being avoided. Returns (N, 2) points.

    Integrated with classic RK4 on the unit-speed field, so the track's spacing is
    `speed_m_s * dt_s`.
    """

    def unit(p: FloatArray) -> FloatArray:
        f = field(p, ellipse, direction, mu, form)
        n = float(np.hypot(f[0], f[1]))
        return f / n if n > 1e-12 else np.zeros(2)

    steps = round(duration_s / dt_s)
    h = speed_m_s * dt_s
    track = np.empty((steps + 1, 2))
    p = np.asarray(start, dtype=np.float64)
    track[0] = p
    for i in range(steps):
        k1 = unit(p)
        k2 = unit(p + 0.5 * h * k1)
        k3 = unit(p + 0.5 * h * k2)
        k4 = unit(p + h * k3)
        p = p + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        track[i + 1] = p
    return track
