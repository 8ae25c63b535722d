# Circles crossing the start-target segment back and forth at 0.2-0.5 m/s, timed to meet a robot driving it at 0.9 m/s (the movers family).
# Drawn by lcnav_core.families.family_scenario('movers', numpy.random.default_rng([14, 0])), rounded to mm.
name: movers
arena: [0, 0, 20, 20]
timeout_s: 120
robot: {x_m: 2.162, y_m: 1.222, theta_rad: 0.888, radius_m: 0.3, v_max_m_s: 1.0, w_max_rad_s: 2.0}
target: {x_m: 18.905, y_m: 19.22, radius_m: 0.2}
sensor: {beams: 64, range_max_m: 4.0, sigma_m: 0.01}
obstacles:
  - circle: {x_m: 3.864, y_m: 7.166, radius_m: 0.44}
    motion: {waypoints: [[0.0, 0.0], [5.129, -2.716]], speed_m_s: 0.415}
  - circle: {x_m: 13.072, y_m: 5.419, radius_m: 0.521}
    motion: {waypoints: [[0.0, 0.0], [-4.252, 10.491]], speed_m_s: 0.394}
  - circle: {x_m: 16.146, y_m: 12.428, radius_m: 0.591}
    motion: {waypoints: [[0.0, 0.0], [-2.828, 4.611]], speed_m_s: 0.395}
