"""The ground side of telemetry: a fleet model fed from MQTT, a terminal dashboard, a web map.

Nothing here runs on the vehicle; ``companion monitor`` (companion/cli/monitor.py) wires it up.
"""
