"""Strict JSON for what the daemon publishes and logs: the project's one encoder, follower.core.jsonable
(kept importable from here for the daemon's modules)."""

from follower.core.jsonable import dumps, plain, to_json

__all__ = ["dumps", "plain", "to_json"]
