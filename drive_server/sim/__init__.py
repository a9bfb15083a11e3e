"""The built-in headless simulator (see docs/simulator.md).

A stand-in for the Udacity simulator that runs anywhere: tracks modelled on the lake track,
three 320x160 cameras, a car with the Unity car's units and limits, an expert driver and a
recorder that writes Unity-style training data, a Gymnasium-style env, and a client of any
drive server that behaves like the Unity client on the wire (drive_server.sim.session).
"""
from __future__ import annotations

#: Seconds of simulated time per server reply in lockstep mode.
LOCKSTEP_DT_S = 0.05
#: Fixed physics step of the car model (one home: models.core.vehicle, shared with the real-frame closed loop).
from models.core.vehicle import PHYSICS_DT_S  # noqa: E402
#: Rate of the Unity recorder (rows per second of simulated time).
RECORD_HZ = 15.0

__all__ = ["LOCKSTEP_DT_S", "PHYSICS_DT_S", "RECORD_HZ"]
