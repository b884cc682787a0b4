"""Simulation with truth: flights, sensor errors, and the filter scored against them.

* ``trajectory``: segment-based flights (take-off, climbs, coordinated turns, figure-eight)
  with WGS-84 truth and ideal IMU increments;
* ``sensors``: IMU (NavParams' noise convention), GNSS (faults, spoofing), optical, baro errors;
* ``run``: drive NavFilter over a simulated flight, record errors, covariance, NEES and NIS;
* ``riccati``: steady-state accuracy bound of the filter under Table 1 assumptions;
* ``source``: simulated flights as a source for the simulated autopilot (``autopilot``);
* ``camera``: synthetic camera frames rendered from map tiles.
"""
