# A barrier of 0.3 m thick walls across the arena with one opening (obstacles 0, 1), a corridor at the opening (obstacles 2, 3), the arena's own walls and long thin walls elsewhere (the walls family).
# Drawn by lcnav_core.families.family_scenario('walls', numpy.random.default_rng([13, 1])), rounded to mm.
name: walls
arena: [0, 0, 20, 20]
timeout_s: 120
robot: {x_m: 1.067, y_m: 1.532, theta_rad: 2.397, radius_m: 0.3, v_max_m_s: 1.0, w_max_rad_s: 2.0}
target: {x_m: 18.243, y_m: 17.932, radius_m: 0.2}
sensor: {beams: 64, range_max_m: 4.0, sigma_m: 0.01}
obstacles:
  - rectangle: {x_m: 8.363, y_m: 5.858, length_m: 0.3, width_m: 11.715, angle_rad: 0.0}
  - rectangle: {x_m: 8.363, y_m: 16.818, length_m: 0.3, width_m: 6.364, angle_rad: 0.0}
  - rectangle: {x_m: 10.335, y_m: 11.565, length_m: 3.642, width_m: 0.3, angle_rad: 0.0}
  - rectangle: {x_m: 10.335, y_m: 13.786, length_m: 3.642, width_m: 0.3, angle_rad: 0.0}
  - rectangle: {x_m: 10.0, y_m: 0.05, length_m: 20.0, width_m: 0.1, angle_rad: 0.0}
  - rectangle: {x_m: 10.0, y_m: 19.95, length_m: 20.0, width_m: 0.1, angle_rad: 0.0}
  - rectangle: {x_m: 0.05, y_m: 10.0, length_m: 0.1, width_m: 19.799, angle_rad: 0.0}
  - rectangle: {x_m: 19.95, y_m: 10.0, length_m: 0.1, width_m: 19.799, angle_rad: 0.0}
  - rectangle: {x_m: 3.059, y_m: 14.931, length_m: 4.706, width_m: 0.3, angle_rad: 1.385}
  - rectangle: {x_m: 17.005, y_m: 3.714, length_m: 3.739, width_m: 0.3, angle_rad: -0.168}
  - rectangle: {x_m: 15.43, y_m: 15.509, length_m: 4.914, width_m: 0.3, angle_rad: -1.346}
