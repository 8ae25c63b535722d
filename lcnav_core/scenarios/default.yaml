# The default scenario: a 20 m x 20 m arena crossed corner to corner, with obstacles of every
# kind the method meets: a long tilted ellipse straight ahead, overlapping ellipses, a circle,
# an oriented rectangle (a wall segment) and an L-shaped wall.
name: default
arena: [0, 0, 20, 20]
timeout_s: 120
robot: {x_m: 1.5, y_m: 1.5, theta_rad: 0.3, radius_m: 0.3, v_max_m_s: 1.0, w_max_rad_s: 2.0}
target: {x_m: 18.5, y_m: 18.5, radius_m: 0.2}
sensor: {beams: 64, range_max_m: 4.0, sigma_m: 0.01}
obstacles:
  - ellipse: {x_m: 5.0, y_m: 5.2, a_m: 1.5, b_m: 0.5, omega_rad: -0.6}
  - ellipse: {x_m: 9.0, y_m: 8.6, a_m: 1.0, b_m: 0.6, omega_rad: 0.4}
  - ellipse: {x_m: 10.2, y_m: 9.6, a_m: 0.9, b_m: 0.5, omega_rad: 1.2}
  - circle: {x_m: 13.0, y_m: 12.5, radius_m: 0.7}
  - rectangle: {x_m: 15.6, y_m: 15.0, length_m: 2.4, width_m: 0.4, angle_rad: -0.9}
  - polygon: {vertices: [[6.0, 12.0], [8.5, 12.0], [8.5, 12.3], [6.3, 12.3], [6.3, 14.5], [6.0, 14.5]]}
