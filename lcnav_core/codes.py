"""The navigator's codes and their names: controllers, limit-cycle phases and switch events
(SPEC §3.12) as the traces carry them. A module of constants alone, so that what only reads
traces (the plots, in a process that never loads the compiled kernels) can name them without
importing the navigator; `lcnav_core.navigator` and its kernels take them from here."""

from __future__ import annotations

# Controller codes (NavigatorState.controller, Trace.controller).
ATTRACTION, AVOIDANCE, REACHED = 0, 1, 2
CONTROLLER_NAMES = ("attraction", "avoidance", "reached")
# Phase codes.
PHASE_NONE, PHASE_ATTRACTIVE, PHASE_REPULSIVE = 0, 1, 2
PHASE_NAMES = ("none", "attractive", "repulsive")
# Switch events (SPEC §3.12), as bits of Trace.events.
EVENT_CONTROLLER, EVENT_OBSTACLE, EVENT_REPULSIVE, EVENT_SETPOINT_JUMP, EVENT_TARGET = (
    1, 2, 4, 8, 16)
EVENT_NAMES = {
    EVENT_CONTROLLER: "controller_switch",
    EVENT_OBSTACLE: "obstacle_switch",
    EVENT_REPULSIVE: "phase_repulsive",
    EVENT_SETPOINT_JUMP: "setpoint_jump",
    EVENT_TARGET: "target_change",
}
