"""follower: fly a quadrotor 1.5 m in front of a person's head with learned vision policies."""

__version__ = "0.1.0"
