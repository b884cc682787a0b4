"""The fuzzing bench's targets (``tools/fuzz.py``): MAVLink at a running service, damaged files
at ``companion replay``, MQTT payloads at the ground monitor."""
