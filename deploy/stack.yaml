# The processes of the local lcnav stack, read by `lcnav up` (lcnav/launcher.py).
#
# Each service:
#   module     run as `python -m MODULE`, so the launcher's own environment is used
#   args       with {placeholders} filled by the launcher: out, scenario, seed, mode,
#              perception, robot, rate, nav_flags, wait_for, robots
#   when       always | estimated (--perception estimated) | video (unless --no-video)
#   restart    what a crash does: stop = end the stack; restart = start it again with
#              exponential backoff (`lcnav up --no-restart` makes every crash stop the stack)
#   nice       niceness added, so observers (logger, renderer) use the CPU the control loop
#              leaves idle instead of slowing it
#   per_robot  one instance per robot with `lcnav up --robots N`
#   grace_s    after SIGTERM, how long before SIGKILL (default 8 s)
#   idle       run under Linux SCHED_IDLE: only on CPU time nothing else wants
#   stop_first it commands the vehicle (the simulated world, the MAVLink bridge): every
#              shutdown stops it before any other service, so a zero command comes first
#   publishes  the registry topics it puts (services/bus/topics.py): on the run's authenticated
#              bus (lcnav/bus.py) the router accepts from this process only these (on its
#              robot), its own stats/<name> and its liveliness token; a service declaring a
#              publisher for a topic not listed fails at start, naming this list (`lcnav up
#              --open-bus` has no such rules)
# Services start in this order; the world starts last and waits for the others' liveliness
# tokens before tick 0.
#
# Every failure ends safe: while the navigator is down the world gets no fresh command and
# stops the robot (lockstep: a missed tick is a zero command; real time: a command older than
# 0.3 s means stop); while the estimator is down the navigator's obstacles go stale and it
# commands a stop instead of driving blind; a restarted logger writes a new segment
# (log.1.mcap, ...) and the old one stays readable. The world is the robot: if it dies the run
# is over, so its policy is stop.
services:
  # First, so that it stops last: it renders the log the logger writes (no subscriber on
  # the bus) and finishes once the logger has closed the file.
  - name: renderer
    module: services.renderer
    publishes: []
    args: [--out, "{out}/video.mp4", --from-log, "{out}/log.mcap", --scenario,
           "{scenario}", --mode, "{mode}"]
    when: video
    restart: restart
    nice: 10
    grace_s: 300  # in lockstep it draws the whole log after the run
    idle: true  # draws only on CPU time the loop and the logger leave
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
    args: [--scenario, "{scenario}", --mode, "{mode}"]
    when: estimated
    restart: restart
    per_robot: true
  - name: navigator
    module: services.navigator
    publishes: [cmd_vel, nav_state, safety]
    args: [--scenario, "{scenario}", --mode, "{mode}", --perception, "{perception}",
           "{nav_flags}"]
    when: always
    restart: restart
    per_robot: true
  - name: world
    module: services.world
    publishes: [clock, pose, truth, scan, obstacles, goal, events, result]
    args: [--scenario, "{scenario}", --mode, "{mode}", --seed, "{seed}", --perception,
           "{perception}", --rate, "{rate}", --wait-for, "{wait_for}", --robots, "{robots}"]
    when: always
    restart: stop
    stop_first: true  # the world is the robot: it stops integrating first
