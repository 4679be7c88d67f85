"""MAVLink edge of the project: per-peer codec and per-autopilot quirks (as data)."""
