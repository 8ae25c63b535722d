"""The one place where lcnav_core's types and the Zenoh messages meet.

Every conversion is exact for floats (JSON carries Python's shortest round-trip repr), which
is what lets a lockstep run over Zenoh reproduce the in-process simulator bit for bit.

The messages a service sends every tick are built with ``Message.from_dict`` from builtin values:
the same validation as the constructor (types, bounds, cross-field checks) in one msgspec
conversion, where the constructor converts a second copy to normalise numpy values (a third of
the cost, measured: a Pose 3.5 us against 11 us, an Obstacles of 4 tracks 35 us against 100 us).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from lcnav_core.navigator import (
    CONTROLLER_NAMES,
    EVENT_NAMES,
    PHASE_NAMES,
    NavigatorParams,
    Obstacles,
    Trace,
    event_names,
)
from lcnav_core.perception import obstacles_from_tracks
from lcnav_core.placement import VehicleModel, navigator_for_vehicle
from lcnav_core.safety import FILTER_NAMES, INTERVENTIONS
from lcnav_core.scan import Scan
from lcnav_core.scenario import Scenario
from lcnav_core.world import beam_angles
from lcnav_core.world_tick import TickCommands
from services.bus import messages as msgs

_NO_COVARIANCE: msgs.Covariance = ((0.0,) * 5,) * 5


def scan_to_msg(scan: Scan, tick: int, stamp_s: float, angle_min_rad: float,
                angle_increment_rad: float) -> msgs.Scan:
    ranges = [r if h else None for r, h in zip(scan.ranges_m.tolist(), scan.hit.tolist(),
                                                 strict=True)]
    return msgs.Scan.from_dict({
        "stamp_s": float(stamp_s), "seq": 0, "tick": int(tick), "pose": scan.pose.tolist(),
        "angle_min_rad": float(angle_min_rad), "angle_increment_rad": float(angle_increment_rad),
        "range_max_m": float(scan.range_max_m), "ranges": ranges})


def scan_from_msg(msg: msgs.Scan, sigma_m: float) -> Scan:
    """The core Scan of a message (None ranges -> no hit). Raises LcnavInputError on
    non-finite values (the message decoder already rejects them)."""
    n = len(msg.ranges)
    hit = np.array([r is not None for r in msg.ranges], dtype=bool)
    ranges = np.array([msg.range_max_m if r is None else r for r in msg.ranges], dtype=np.float64)
    return Scan(t_s=msg.stamp_s, pose=np.array(msg.pose, dtype=np.float64),
                angles_rad=beam_angles(msg.angle_min_rad, msg.angle_increment_rad, n),
                ranges_m=ranges, hit=hit, range_max_m=msg.range_max_m, sigma_m=sigma_m)


def track_fields(oid: int, ellipse: Any, velocity: Any, n_points: int = 0,
                 last_seen_s: float = 0.0, covariance: Any = None) -> dict[str, Any]:
    """The fields of a message Track, as builtin values (see ``track_msg``)."""
    cov = _NO_COVARIANCE if covariance is None else np.asarray(covariance, np.float64).tolist()
    return {"id": int(oid), "ellipse": np.asarray(ellipse, np.float64).tolist(),
            "covariance": cov, "n_points": int(n_points), "last_seen_s": float(last_seen_s),
            "vx_m_s": float(velocity[0]), "vy_m_s": float(velocity[1])}


def track_msg(oid: int, ellipse: Any, velocity: Any, n_points: int = 0, last_seen_s: float = 0.0,
              covariance: Any = None) -> msgs.Track:
    """A core track as a message Track: id, ellipse (5,) (h, k, A, B, Omega), velocity (2,) m/s
    and, from the estimator, its points, last time seen (s) and covariance (5, 5; zeros when
    None). The one conversion of tracks into messages (``obstacles_msg`` builds a whole set
    from ``track_fields``); `obstacles_to_core` is the way back."""
    return msgs.Track(**track_fields(oid, ellipse, velocity, n_points, last_seen_s, covariance))


def obstacles_msg(tracks: list[dict[str, Any]], tick: int, stamp_s: float,
                  source: str) -> msgs.Obstacles:
    """An Obstacles message of tracks given as ``track_fields``, validated in one pass."""
    return msgs.Obstacles.from_dict({"stamp_s": float(stamp_s), "seq": 0, "tick": int(tick),
                                     "source": source, "tracks": tracks})


def obstacles_to_core(msg: msgs.Obstacles) -> Obstacles:
    """The navigator's arrays (B = 1) of an obstacles message, in message order: the one
    conversion of message tracks into core arrays (`lcnav_core.perception.obstacles_from_tracks`,
    which the in-process estimator path calls too, so both give identical arrays)."""
    return obstacles_from_tracks([[(t.id, t.ellipse, (t.vx_m_s, t.vy_m_s)) for t in msg.tracks]])


def truth_msg(scenario: Scenario, truth: np.ndarray, velocity: np.ndarray,
              tick: int, stamp_s: float) -> msgs.Truth:
    """Every true obstacle of a batch-of-one world at one instant (row 0 of `truth`)."""
    obstacles = []
    for i, o in enumerate(scenario.obstacles):
        offset = truth[0, i, :2] - np.asarray(o.ellipse[:2])
        verts = tuple((float(x + offset[0]), float(y + offset[1])) for x, y in o.vertices)
        obstacles.append(msgs.TruthObstacle(
            id=o.id, kind=o.kind, ellipse=tuple(float(v) for v in truth[0, i]),  # type: ignore[arg-type]
            vertices=verts, vx_m_s=float(velocity[0, i, 0]), vy_m_s=float(velocity[0, i, 1])))
    return msgs.Truth(stamp_s=stamp_s, seq=0, tick=tick, obstacles=tuple(obstacles),
                      target=tuple(float(v) for v in scenario.target))  # type: ignore[arg-type]


def nav_state_msg(trace: Trace, tick: int, stamp_s: float, stop_reason: str = "") -> msgs.NavState:
    """Row 0 of a navigator trace as a NavState message."""
    f = {name: getattr(trace, attr)[0].item() for name, attr in _NAV_STATE_FLOATS}
    return msgs.NavState.from_dict(f | {
        "stamp_s": float(stamp_s), "seq": 0, "tick": int(tick),
        "controller": CONTROLLER_NAMES[int(trace.controller[0])] if not stop_reason else "stopped",
        "avoided_id": int(trace.avoided_id[0]), "direction": int(trace.direction[0]),
        "phase": PHASE_NAMES[int(trace.phase[0])], "stability_ok": bool(trace.stability_ok[0]),
        "events": event_names(int(trace.events[0])), "stop_reason": stop_reason,
        "filter": FILTER_NAMES[int(trace.filter_code[0])],
        "filter_stability_ok": bool(trace.filter_stability_ok[0])})


_NAV_STATE_FLOATS = (
    ("theta_d_rad", "theta_d"), ("theta_e_rad", "theta_e"), ("v_nominal_m_s", "v_nominal"),
    ("w_nominal_rad_s", "w_nominal"), ("v_m_s", "v"), ("w_rad_s", "w"), ("G_v", "g_v"),
    ("G_w", "g_w"), ("T_s", "horizon_s"), ("V", "lyapunov"),
    ("v_unfiltered_m_s", "v_unfiltered"), ("w_unfiltered_rad_s", "w_unfiltered"))
"""NavState's float fields and the Trace arrays they are read from (row 0)."""


def safety_msg(trace: Trace, command: np.ndarray, tick: int, stamp_s: float) -> msgs.SafetyState:
    """Row 0 of a navigator trace's safety-layer fields, with the command (1, 2) sent."""
    v, w = command[0].tolist()
    vu, wu = trace.v_unfiltered[0].item(), trace.w_unfiltered[0].item()
    code = int(trace.filter_code[0])
    h = trace.h_min_m[0].item()
    return msgs.SafetyState.from_dict({
        "stamp_s": float(stamp_s), "seq": 0, "tick": int(tick), "v_unfiltered_m_s": vu,
        "w_unfiltered_rad_s": wu, "v_m_s": v, "w_rad_s": w, "dv_m_s": v - vu, "dw_rad_s": w - wu,
        "filter": FILTER_NAMES[code], "intervened": code in INTERVENTIONS,
        "h_min_m": h if math.isfinite(h) else None})


def filter_code(name: str) -> int:
    """A NavState's `filter` name back to lcnav_core.safety's FILTER_* code."""
    return FILTER_NAMES.index(name) if name in FILTER_NAMES else 0


def tick_commands(command: np.ndarray, state: msgs.NavState | None) -> TickCommands:
    """One robot's applied command (1, 2) with what the navigator's state of that tick says
    about it, for the world's metrics (None: no state came; the command is a stop)."""
    if state is None:
        return TickCommands.unreported(command)
    return TickCommands(command, np.array([event_bits(state.events)]),
                        np.array([state.stability_ok]), np.array([filter_code(state.filter)]),
                        np.array([[state.v_unfiltered_m_s, state.w_unfiltered_rad_s]]),
                        np.array([state.filter_stability_ok]))


def event_bits(names: tuple[str, ...]) -> int:
    return sum(_EVENT_BITS.get(n, 0) for n in names)


_EVENT_BITS = {v: k for k, v in EVENT_NAMES.items()}


def vehicle_model(limits: msgs.VehicleLimits) -> VehicleModel:
    """The core's vehicle model from the bridge's vehicle_limits message."""
    return VehicleModel(kind=limits.kinematic, r_min_m=limits.r_min_m,
                        v_max_m_s=limits.v_max_m_s, w_max_rad_s=limits.w_max_rad_s,
                        lateral_accel_max_m_s2=limits.lateral_accel_max_m_s2,
                        accel_max_m_s2=limits.accel_max_m_s2,
                        decel_max_m_s2=limits.decel_max_m_s2,
                        alpha_max_rad_s2=limits.alpha_max_rad_s2,
                        command_timeout_s=limits.command_timeout_s)


def navigator_params_for(params: NavigatorParams, limits: msgs.VehicleLimits) -> NavigatorParams:
    """The navigator's parameters planned for the vehicle of ``limits`` (never faster or
    turning harder than ``params``: lcnav_core.placement.navigator_for_vehicle)."""
    return navigator_for_vehicle(params, vehicle_model(limits))
