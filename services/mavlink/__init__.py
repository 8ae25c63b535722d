"""MAVLink adapter: a pure codec (`codec.py`), the one blocking link loop (`link.py`) and the
vehicle's limits from its parameters (`params.py`).

NED, degrees and centidegrees exist only inside this package; everything it hands to the rest
of lcnav is SI and ENU (x east, y north, theta counter-clockwise from +x, SPEC §0).
"""
