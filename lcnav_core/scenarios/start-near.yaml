# The start disc 0.1-0.4 m from the surface of obstacle 0 (the start-near family).
# Drawn by lcnav_core.families.family_scenario('start-near', numpy.random.default_rng([16, 0])), rounded to mm.
name: start-near
arena: [0, 0, 20, 20]
timeout_s: 120
robot: {x_m: 1.634, y_m: 1.361, theta_rad: 0.763, radius_m: 0.3, v_max_m_s: 1.0, w_max_rad_s: 2.0}
target: {x_m: 17.688, y_m: 18.196, radius_m: 0.2}
sensor: {beams: 64, range_max_m: 4.0, sigma_m: 0.01}
obstacles:
  - ellipse: {x_m: 1.316, y_m: 3.101, a_m: 1.362, b_m: 1.192, omega_rad: -1.432}
  - ellipse: {x_m: 3.696, y_m: 13.912, a_m: 0.571, b_m: 0.555, omega_rad: 0.602}
  - ellipse: {x_m: 7.695, y_m: 15.388, a_m: 0.855, b_m: 0.581, omega_rad: 0.563}
  - ellipse: {x_m: 1.53, y_m: 14.598, a_m: 1.141, b_m: 0.34, omega_rad: 0.949}
  - ellipse: {x_m: 7.424, y_m: 1.159, a_m: 1.168, b_m: 0.829, omega_rad: 0.413}
  - ellipse: {x_m: 14.715, y_m: 10.464, a_m: 1.241, b_m: 0.894, omega_rad: 0.951}
  - ellipse: {x_m: 7.026, y_m: 6.382, a_m: 1.137, b_m: 0.389, omega_rad: -1.119}
  - ellipse: {x_m: 3.936, y_m: 9.205, a_m: 1.076, b_m: 0.875, omega_rad: 0.01}
  - ellipse: {x_m: 19.118, y_m: 1.773, a_m: 0.577, b_m: 0.333, omega_rad: 0.806}
  - ellipse: {x_m: 13.074, y_m: 1.514, a_m: 0.555, b_m: 0.354, omega_rad: 1.189}
  - ellipse: {x_m: 2.468, y_m: 18.499, a_m: 0.653, b_m: 0.444, omega_rad: -1.317}
