# An open arena for several robots (`lcnav up crowd --robots N`): the robots start on a circle
# and cross to the antipodal points, meeting in the middle, where two small obstacles sit off
# the centre. The robot and target below are used when it runs with a single robot.
name: crowd
arena: [0, 0, 20, 20]
timeout_s: 120
robot: {x_m: 2.0, y_m: 2.0, theta_rad: 0.785, radius_m: 0.3}
target: {x_m: 18.0, y_m: 18.0, radius_m: 0.3}
obstacles:
  - circle: {x_m: 8.0, y_m: 11.5, radius_m: 0.6}
  - ellipse: {x_m: 12.5, y_m: 8.0, a_m: 1.0, b_m: 0.4, omega_rad: 0.5}
