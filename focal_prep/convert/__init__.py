"""Converters that bring recordings into LeRobot v3.0, so everything downstream is the same."""
