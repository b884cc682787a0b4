"""Tests against real autopilot SITL binaries (skipped where none is available)."""
