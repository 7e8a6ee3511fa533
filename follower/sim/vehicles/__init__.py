"""Simulated vehicles in their own process, speaking the real protocols (MAVLink for ArduPilot and PX4,
ARSDK3 for the Bebop 2) on loopback sockets: the far end of the hardware-in-the-loop tests."""
