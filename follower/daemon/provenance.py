"""What a flight log records about how it was flown (its MCAP metadata records, Foxglove's file info):
the package and its git commit when it runs from a checkout, the config, each policy's manifest hash,
and the vehicle. A log then says which code, settings and policies made it, long after they changed."""

from __future__ import annotations

import platform
import subprocess
import sys
from pathlib import Path


def git_commit(folder: Path) -> str | None:
    """The commit of the checkout `folder` is in (with "+changes" if it has uncommitted changes), or
    None (an installed package, no git)."""
    try:
        commit = subprocess.run(["git", "-C", str(folder), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=5)
        if commit.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(folder), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return commit.stdout.strip() + ("+changes" if dirty.returncode == 0 and dirty.stdout.strip() else "")


def flight_metadata(config_path: Path, config, argv: list[str]) -> dict[str, dict[str, str]]:
    """name -> record for FlightLog.add_metadata."""
    import follower
    from follower.files import sha256_file
    from follower.policy.manifest import MANIFEST

    package = {"version": follower.__version__, "python": platform.python_version(),
               "command": " ".join(["follower", *argv]), "executable": sys.executable}
    commit = git_commit(Path(follower.__file__).resolve().parent)
    if commit:
        package["git_commit"] = commit
    text = Path(config_path).read_text(errors="replace")
    config_record = {"path": str(Path(config_path).resolve()), "text": text,
                     "resolved": config.model_dump_json()}  # paths joined to the file's folder, defaults filled
    policies = {"dir": str(Path(config.policies.dir).resolve()), "active": config.policies.active}
    for name in config.policies.load:
        policies[f"{name}.manifest_sha256"] = sha256_file(Path(config.policies.dir) / name / MANIFEST)
    link, video = config.link, config.video
    vehicle = {"link": link.kind, "video": video.kind}
    for key in ("address", "autopilot", "host"):
        if hasattr(link, key):
            vehicle[key] = str(getattr(link, key))
    if hasattr(video, "url"):
        vehicle["video_url"] = video.url
    return {"follower": package, "config": config_record, "policies": policies, "vehicle": vehicle}
