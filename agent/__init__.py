"""EWR: Energy-Aware Wind-Resilient Routing for truck-assisted multi-UAV delivery."""

__version__ = "0.1.0"
