"""Emulators of the hardware lcnav drives, apart from the production services: `rover_sim`,
the MAVLink rover autopilot that behaves like ArduPilot Rover SITL (tests, benchmarks and
users without a SITL binary)."""
