"""Fixtures shared across the test folders (``tests/support``, on the path via pyproject)."""

pytest_plugins = ["support.brokers", "support.logfiles", "support.maps", "support.recordings"]
