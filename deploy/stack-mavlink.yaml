# The processes of `lcnav up SCENARIO --vehicle mavlink:URL [--arm]` (lcnav/launcher.py):
# MAVLink mode (SPEC §5). The autopilot owns the motion: the bridge (`mavlink`) turns cmd_vel
# into guided setpoints and publishes the vehicle's pose; `world` (services.vehicle_world)
# places the scenario's virtual obstacles and target around the vehicle's start pose and
# publishes perception, collisions and metrics, never a pose. Real time only.
#
# Keys as in stack.yaml. The bus's access control (`publishes`) makes the bridge the only
# source of the pose and of vehicle_status: the world here may not put a pose.
# Placeholders as in stack.yaml, plus: url (the MAVLink connection), autopilot (ardupilot |
# px4), bridge_flags (--wp-speed, --arm, --signing-key FILE). The navigator plans with the
# vehicle's own limits: the bridge reads its parameters (TURN_RADIUS, WP_SPEED, ATC_*, ...)
# and publishes vehicle_limits; --vehicle-limits makes the navigator wait for them before it
# commands any motion. The launcher records the navigator's resulting parameters in
# DIR/scenario-vehicle.yaml.
#
# Failures end safe: navigator or estimator down -> no fresh cmd_vel -> the bridge sends zero
# speed after 0.5 s and asks HOLD 1.5 s later; bridge down -> ArduPilot's own 3 s guided
# timeout stops the rover (the bridge restarts and reconnects); world down -> the run is over.
services:
  # First, so that it stops last: it renders the log the logger writes (no subscriber on
  # the bus) and finishes once the logger has closed the file.
  - name: renderer
    module: services.renderer
    publishes: []
    grace_s: 300
    args: [--out, "{out}/video.mp4", --from-log, "{out}/log.mcap", --scenario,
           "{scenario}", --mode, realtime]
    when: video
    restart: restart
    nice: 10
  - name: logger
    module: services.logger
    publishes: []
    args: [--out, "{out}/log.mcap"]
    when: always
    restart: restart
    nice: 5
    # it writes its queue out and closes the file (index, summary) on SIGTERM: on a loaded
    # machine that can take more than the default 8 s, and a KILL would leave the file
    # without its summary
    grace_s: 60
  - name: estimator
    module: services.estimator
    publishes: [obstacles]
    args: [--scenario, "{scenario}", --mode, realtime]
    when: estimated
    restart: restart
  - name: navigator
    module: services.navigator
    publishes: [cmd_vel, nav_state, safety]
    args: [--scenario, "{scenario}", --mode, realtime, --vehicle-limits, "{nav_flags}"]
    when: always
    restart: restart
  - name: mavlink
    module: services.mavlink_bridge
    publishes: [pose, vehicle_status, vehicle_limits]
    args: [--url, "{url}", --autopilot, "{autopilot}", "{bridge_flags}"]
    when: always
    restart: restart
    stop_first: true  # its zero setpoint is the first act of every shutdown
  - name: world
    module: services.vehicle_world
    publishes: [clock, truth, scan, obstacles, goal, events, result]
    args: [--scenario, "{scenario}", --seed, "{seed}", --perception, "{perception}", --rate,
           "{rate}", --wait-for, "{wait_for}", --placed-out, "{out}/scenario-placed.yaml"]
    when: always
    restart: stop
