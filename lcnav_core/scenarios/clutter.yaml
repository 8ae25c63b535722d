# 25 ellipses in the 20 x 20 m arena (the clutter family of lcnav bench).
# Drawn by lcnav_core.families.family_scenario('clutter', numpy.random.default_rng([11, 0])), rounded to mm.
name: clutter
arena: [0, 0, 20, 20]
timeout_s: 120
robot: {x_m: 0.757, y_m: 1.499, theta_rad: -2.212, radius_m: 0.3, v_max_m_s: 1.0, w_max_rad_s: 2.0}
target: {x_m: 18.703, y_m: 17.557, radius_m: 0.2}
sensor: {beams: 64, range_max_m: 4.0, sigma_m: 0.01}
obstacles:
  - ellipse: {x_m: 18.564, y_m: 1.408, a_m: 0.543, b_m: 0.413, omega_rad: 1.408}
  - ellipse: {x_m: 7.38, y_m: 10.228, a_m: 1.129, b_m: 0.328, omega_rad: -0.706}
  - ellipse: {x_m: 15.761, y_m: 13.407, a_m: 0.964, b_m: 0.619, omega_rad: 0.995}
  - ellipse: {x_m: 11.832, y_m: 4.706, a_m: 1.282, b_m: 0.339, omega_rad: 1.154}
  - ellipse: {x_m: 9.341, y_m: 5.543, a_m: 0.491, b_m: 0.325, omega_rad: 1.244}
  - ellipse: {x_m: 2.954, y_m: 13.467, a_m: 0.622, b_m: 0.292, omega_rad: 1.261}
  - ellipse: {x_m: 13.947, y_m: 6.786, a_m: 0.419, b_m: 0.418, omega_rad: -1.069}
  - ellipse: {x_m: 9.194, y_m: 13.821, a_m: 0.46, b_m: 0.42, omega_rad: -1.464}
  - ellipse: {x_m: 3.913, y_m: 1.238, a_m: 1.058, b_m: 0.223, omega_rad: 1.243}
  - ellipse: {x_m: 16.103, y_m: 3.803, a_m: 0.502, b_m: 0.289, omega_rad: -1.514}
  - ellipse: {x_m: 14.542, y_m: 9.864, a_m: 1.338, b_m: 0.559, omega_rad: -0.888}
  - ellipse: {x_m: 6.286, y_m: 14.93, a_m: 0.444, b_m: 0.299, omega_rad: -1.359}
  - ellipse: {x_m: 4.902, y_m: 16.904, a_m: 1.216, b_m: 0.872, omega_rad: 0.144}
  - ellipse: {x_m: 13.846, y_m: 15.621, a_m: 1.42, b_m: 0.964, omega_rad: -1.1}
  - ellipse: {x_m: 2.872, y_m: 8.863, a_m: 1.265, b_m: 1.009, omega_rad: 1.24}
  - ellipse: {x_m: 0.708, y_m: 7.188, a_m: 0.579, b_m: 0.255, omega_rad: 1.567}
  - ellipse: {x_m: 4.886, y_m: 7.144, a_m: 0.467, b_m: 0.37, omega_rad: 1.164}
  - ellipse: {x_m: 12.869, y_m: 7.041, a_m: 0.544, b_m: 0.336, omega_rad: -0.581}
  - ellipse: {x_m: 18.145, y_m: 14.005, a_m: 0.473, b_m: 0.387, omega_rad: 0.963}
  - ellipse: {x_m: 16.093, y_m: 15.208, a_m: 0.694, b_m: 0.323, omega_rad: 0.91}
  - ellipse: {x_m: 10.982, y_m: 0.574, a_m: 0.57, b_m: 0.49, omega_rad: 0.94}
  - ellipse: {x_m: 12.739, y_m: 18.036, a_m: 1.231, b_m: 0.865, omega_rad: -0.632}
  - ellipse: {x_m: 7.425, y_m: 1.819, a_m: 1.081, b_m: 0.578, omega_rad: -0.142}
  - ellipse: {x_m: 17.041, y_m: 2.756, a_m: 1.079, b_m: 0.664, omega_rad: -0.271}
  - ellipse: {x_m: 9.988, y_m: 2.683, a_m: 0.963, b_m: 0.331, omega_rad: 1.138}
