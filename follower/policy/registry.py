"""Finds approach kinds and loads policies from their folders.

Approach kinds are discovered through the entry-point group `follower.policies` (name -> Policy
subclass), so a third-party package can add one with

    [project.entry-points."follower.policies"]
    mykind = "mypackage.module:MyPolicy"

and a manifest saying `approach = "MYKIND"`. The built-in a1, a2, a3 are registered the same way in
follower's own pyproject.toml, and are also known directly so that a source checkout works uninstalled.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from pathlib import Path

from follower.policy import WARMUP_TIMEOUT_S
from follower.policy.approaches import A1, A2, A3
from follower.policy.base import Policy, PolicyError

GROUP = "follower.policies"
_BUILTIN: dict[str, type[Policy]] = {"a1": A1, "a2": A2, "a3": A3}


def kinds() -> dict[str, type[Policy]]:
    """Every known approach kind, by lower-case name."""
    found = dict(_BUILTIN)
    for ep in entry_points(group=GROUP):
        name = ep.name.lower()
        if name in _BUILTIN:
            continue
        try:
            cls = ep.load()
        except Exception as exc:  # a broken plugin must not take the daemon down
            raise PolicyError(f"policy kind {ep.name!r} ({ep.value}) cannot be imported: {exc}") from None
        if not (isinstance(cls, type) and issubclass(cls, Policy)):
            raise PolicyError(f"policy kind {ep.name!r} ({ep.value}) is not a follower.policy.base.Policy subclass")
        found[name] = cls
    return found


def load_policy(folder: str | Path) -> Policy:
    """Load the policy in `folder` (its policy.toml and ONNX files), checked against its manifest."""
    from follower.policy.manifest import load_manifest

    folder = Path(folder)
    manifest = load_manifest(folder)
    available = kinds()
    cls = available.get(manifest.approach.lower())
    if cls is None:
        raise PolicyError(
            f"{folder / 'policy.toml'}: approach {manifest.approach!r} is not installed (known: {sorted(available)})"
        )
    return cls.from_manifest(folder, manifest)


def load_policies(directory: str | Path, names: list[str], *, warmup_timeout_s: float = WARMUP_TIMEOUT_S) -> dict[str, Policy]:
    """Load and warm up the named policies from `directory/<name>/`; a warm-up that takes longer than
    warmup_timeout_s refuses its policy (PolicyError)."""
    policies = {}
    for name in names:
        policy = load_policy(Path(directory) / name)
        policy.warm_up(timeout=warmup_timeout_s)
        policies[name] = policy
    return policies
