"""The simulated world: people, an autopilot-level drone, a MuJoCo-rendered room, data acquisition."""
