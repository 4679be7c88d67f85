"""Scenarios, process launcher, batch simulation and the SITL harness."""
