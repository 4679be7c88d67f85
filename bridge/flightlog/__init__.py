"""MCAP flight logs: typed writer, tolerant reader, merge, analysis, replay, conversions.

The writer API (what the bridge daemon calls) is documented in :mod:`bridge.flightlog.writer`
and in ``docs/flight_logs.md``.
"""

from bridge.flightlog.errors import FlightLogError, LogFormatError, TopicTypeError
from bridge.flightlog.writer import FlightLogWriter, vehicle_topic

__all__ = ["FlightLogError", "FlightLogWriter", "LogFormatError", "TopicTypeError", "vehicle_topic"]
