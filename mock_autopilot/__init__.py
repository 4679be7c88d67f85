"""Simulated single-integrator vehicles that speak MAVLink over UDP like PX4/ArduPilot SITL."""
