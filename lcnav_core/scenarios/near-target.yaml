# The target 0.3-1 m from the surface of obstacle 0 (the near-target family).
# Drawn by lcnav_core.families.family_scenario('near-target', numpy.random.default_rng([15, 0])), rounded to mm.
name: near-target
arena: [0, 0, 20, 20]
timeout_s: 120
robot: {x_m: 1.885, y_m: 2.132, theta_rad: 0.45, radius_m: 0.3, v_max_m_s: 1.0, w_max_rad_s: 2.0}
target: {x_m: 18.189, y_m: 17.59, radius_m: 0.2}
sensor: {beams: 64, range_max_m: 4.0, sigma_m: 0.01}
obstacles:
  - ellipse: {x_m: 18.919, y_m: 16.46, a_m: 0.829, b_m: 0.346, omega_rad: 0.108}
  - ellipse: {x_m: 6.62, y_m: 18.172, a_m: 0.914, b_m: 0.746, omega_rad: 1.468}
  - ellipse: {x_m: 15.667, y_m: 7.231, a_m: 1.047, b_m: 0.877, omega_rad: -0.79}
  - ellipse: {x_m: 5.171, y_m: 13.452, a_m: 0.483, b_m: 0.301, omega_rad: -0.795}
  - ellipse: {x_m: 3.441, y_m: 5.206, a_m: 0.622, b_m: 0.345, omega_rad: -1.446}
  - ellipse: {x_m: 9.365, y_m: 8.347, a_m: 1.389, b_m: 0.942, omega_rad: -1.292}
  - ellipse: {x_m: 15.49, y_m: 17.376, a_m: 1.023, b_m: 0.903, omega_rad: -0.504}
  - ellipse: {x_m: 7.634, y_m: 1.428, a_m: 1.162, b_m: 0.647, omega_rad: -1.392}
  - ellipse: {x_m: 12.778, y_m: 17.147, a_m: 0.427, b_m: 0.34, omega_rad: -0.109}
  - ellipse: {x_m: 9.5, y_m: 13.219, a_m: 0.626, b_m: 0.624, omega_rad: 1.367}
  - ellipse: {x_m: 16.578, y_m: 11.691, a_m: 1.316, b_m: 1.166, omega_rad: 0.543}
