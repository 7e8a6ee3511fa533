"""Vehicle link adapters: MAVLink (ArduPilot, PX4), ARSDK3 (Bebop 2), simulated. Codecs are sans-IO."""
