"""Spotter: facade-landmark databases from street-level imagery and OSM, and a visual localizer."""

__version__ = "0.1.0"
