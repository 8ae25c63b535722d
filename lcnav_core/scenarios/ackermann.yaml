# A random protocol scene with a car-like robot: minimum turning radius 0.9 m (the ackermann family).
# Drawn by lcnav_core.families.family_scenario('ackermann', numpy.random.default_rng([17, 0])), rounded to mm.
name: ackermann
arena: [0, 0, 20, 20]
timeout_s: 120
robot: {x_m: 2.19, y_m: 0.822, theta_rad: -1.791, radius_m: 0.3, v_max_m_s: 1.0, w_max_rad_s: 2.0, kind: ackermann, r_min_m: 0.9}
target: {x_m: 18.615, y_m: 18.236, radius_m: 0.2}
sensor: {beams: 64, range_max_m: 4.0, sigma_m: 0.01}
obstacles:
  - ellipse: {x_m: 7.716, y_m: 8.563, a_m: 1.072, b_m: 0.213, omega_rad: 0.743}
  - ellipse: {x_m: 5.081, y_m: 12.083, a_m: 0.492, b_m: 0.443, omega_rad: 1.564}
  - ellipse: {x_m: 0.736, y_m: 11.351, a_m: 1.07, b_m: 0.356, omega_rad: -1.549}
  - ellipse: {x_m: 3.298, y_m: 9.239, a_m: 1.024, b_m: 0.958, omega_rad: -0.151}
  - ellipse: {x_m: 16.298, y_m: 8.023, a_m: 0.623, b_m: 0.565, omega_rad: -0.445}
  - ellipse: {x_m: 6.976, y_m: 19.821, a_m: 1.022, b_m: 0.742, omega_rad: -0.827}
  - ellipse: {x_m: 13.205, y_m: 10.292, a_m: 0.707, b_m: 0.443, omega_rad: 0.408}
  - ellipse: {x_m: 6.215, y_m: 3.427, a_m: 0.777, b_m: 0.518, omega_rad: 0.369}
  - ellipse: {x_m: 10.089, y_m: 0.441, a_m: 0.651, b_m: 0.312, omega_rad: -1.308}
  - ellipse: {x_m: 0.132, y_m: 5.864, a_m: 0.811, b_m: 0.716, omega_rad: 0.461}
