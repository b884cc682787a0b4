"""The SITL loopback flight: a simulated MAVLink autopilot (``autopilot``) flies a simulated
flight (``companion.sim``) while the real ``Service`` navigates it over UDP (``flight``), and
the service's output is scored against the truth (``scoring``)."""
