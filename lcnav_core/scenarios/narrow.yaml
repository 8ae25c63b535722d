# Three gates across the way, each two obstacles 0.3-1.2 m apart surface to surface (obstacles 2k, 2k+1 are gate k), plus ellipses elsewhere (the narrow family).
# Drawn by lcnav_core.families.family_scenario('narrow', numpy.random.default_rng([12, 0])), rounded to mm.
name: narrow
arena: [0, 0, 20, 20]
timeout_s: 120
robot: {x_m: 1.002, y_m: 2.394, theta_rad: -0.943, radius_m: 0.3, v_max_m_s: 1.0, w_max_rad_s: 2.0}
target: {x_m: 17.879, y_m: 17.859, radius_m: 0.2}
sensor: {beams: 64, range_max_m: 4.0, sigma_m: 0.01}
obstacles:
  - ellipse: {x_m: 3.932, y_m: 6.585, a_m: 0.915, b_m: 0.402, omega_rad: -0.727}
  - ellipse: {x_m: 5.264, y_m: 5.401, a_m: 0.555, b_m: 0.464, omega_rad: 0.844}
  - ellipse: {x_m: 8.7, y_m: 10.69, a_m: 0.555, b_m: 0.513, omega_rad: -0.857}
  - ellipse: {x_m: 10.17, y_m: 8.993, a_m: 0.968, b_m: 0.954, omega_rad: -0.857}
  - ellipse: {x_m: 13.611, y_m: 15.906, a_m: 0.923, b_m: 0.645, omega_rad: -1.09}
  - circle: {x_m: 14.97, y_m: 13.297, radius_m: 0.876}
  - ellipse: {x_m: 6.478, y_m: 3.405, a_m: 1.258, b_m: 0.971, omega_rad: 1.302}
  - ellipse: {x_m: 5.822, y_m: 18.373, a_m: 1.301, b_m: 0.645, omega_rad: -1.249}
  - ellipse: {x_m: 15.268, y_m: 17.581, a_m: 1.458, b_m: 1.322, omega_rad: -0.815}
  - ellipse: {x_m: 13.897, y_m: 1.364, a_m: 0.632, b_m: 0.233, omega_rad: -0.978}
  - ellipse: {x_m: 13.748, y_m: 6.203, a_m: 1.161, b_m: 1.037, omega_rad: -1.314}
  - ellipse: {x_m: 18.847, y_m: 2.909, a_m: 0.973, b_m: 0.284, omega_rad: -1.189}
