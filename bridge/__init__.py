"""Offboard bridge: navigation-function guidance flown over MAVLink."""
