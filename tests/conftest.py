"""Test-wide settings."""

from hypothesis import settings

# Hypothesis's default 200 ms deadline per example is a wall-clock assertion: on a loaded
# 2-core machine it fails tests whose behaviour is right. Tests assert behaviour, never time.
settings.register_profile("lcnav", deadline=None)
settings.load_profile("lcnav")
