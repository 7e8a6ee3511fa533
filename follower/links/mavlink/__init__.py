"""The MAVLink vehicle link (ArduPilot Copter, PX4), companion side.

codec (sans-IO framing around pymavlink's generated MAVLink object), frames (NED/FRD <-> our frames),
autopilots (one class per flavour: command encoding, modes, operator actions), timesync (vehicle time
onto our clock), transport (thin asyncio shells for UDP, TCP and serial), link (the Link itself).
"""
