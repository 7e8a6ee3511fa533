"""The Parrot Bebop 2 over ARSDK3 (Wi-Fi, no ROS): a TCP JSON handshake, then ARCommands in ARNetworkAL
frames over UDP. `codec` and `discovery` are sans-IO; `link.BebopLink` is the thin asyncio edge."""
