"""docs/results.md from the experiments' own outputs: every table and figure, the command that made it,
and the paper's figures beside ours.

Each experiment command writes its tables (`*.md`), figures (`*.png`) and `command.txt` (the command
line that made them) into its --out folder; `follower experiments report` stitches the folders it is
given into one page and copies their figures next to it (`img/results/`), so the page never shows a
table or a figure that no command produced. Hand-written commentary comes from `--notes` (markdown,
inserted after the title), because what the figures mean is for a person to say.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from follower.experiments import COMMAND_FILE
from follower.files import write_text_atomic
from follower.learn.evaluation import PAPER_R2

# (section title, the folder's tables, its figures, what the paper reports for it)
SECTIONS = {
    "r2": ("R² per control variable on unseen users (the paper's Table / Figure 4 at 50k frames)",
           ("r2.md",), ("r2.png",),
           "The paper, real data, 12 training users, 50k frames: " + ", ".join(f"{k} {v:.2f}" for k, v in PAPER_R2.items())
           + " (all three approaches alike)."),
    "robustness": ("R² on far users, crowds, dark rooms and look-away, beside the standard test set",
                   ("robustness.md",), ("robustness.png",),
                   "The paper tested on recordings of its own room and users; it reports no such sets."),
    "sweep": ("R² versus training-set size (the paper's Figure 4)",
              ("sweep.md",), ("r2_vs_size.png", "timeseries.png", "scatter.png", "frames.png"),
              "The paper: R² rises with T and levels off after about 10k frames; A1, A2 and A3 end within a few "
              "hundredths of each other at 50k (the values of the R² section)."),
    "sweep_paper": ("R² versus training-set size, the paper's preset (50, 20, 10, 5, 2, 2, 2, 2 replicas, early stopping)",
                    ("sweep.md",), ("r2_vs_size.png", "timeseries.png", "scatter.png", "frames.png"),
                    "The paper: as in the section above; its spread over replicas is widest at the small sizes."),
    "closed_loop": ("Closed loop with a moving user", ("closed_loop.md",), ("trajectories.png",),
                    "The paper flew real users; it reports trajectories and qualitative behaviour, no per-person error table."),
    "approach": ("Approaching a still user from 90, 45 and 0 degrees (the paper's Figures 6 and 7)",
                 ("approach.md",), ("approach-90.png", "approach.png"),
                 "The paper: all three approaches reach the target from every start angle; trajectories only, "
                 "no table of times or errors."),
}


class ReportError(Exception):
    """A folder that is missing what its section needs."""


def _sweep_progress(folder: Path) -> str:
    """How far a sweep has come: finished replicas of those planned, per size."""
    record = folder / "sweep.json"
    if not record.exists():
        return ""
    plan = json.loads(record.read_text())
    done = {p.parent.parent.name: 0 for p in folder.glob("T*/r*/result.json")}
    for p in folder.glob("T*/r*/result.json"):
        done[p.parent.parent.name] += 1
    parts = [f"T = {t}: {done.get(f'T{t:05d}', 0)}/{n}" for t, n in zip(plan["sizes"], plan["replicas"])]
    total, planned = sum(done.values()), sum(plan["replicas"])
    state = "complete" if total >= planned else f"**partial: {total} of {planned} replicas finished**"
    return f"Progress ({state}): " + ", ".join(parts) + "."


def section(kind: str, folder: str | Path, images: Path, page: Path) -> str:
    title, tables, figures, paper = SECTIONS[kind]
    folder = Path(folder)
    present = [t for t in tables if (folder / t).is_file()]
    if not present:
        raise ReportError(f"{folder}: no {' or '.join(tables)} (is it the output folder of `experiments {kind.replace('_', '-')}`?)")
    lines = [f"## {title}", ""]
    command = folder / COMMAND_FILE
    lines += ["```sh", command.read_text().strip() if command.is_file() else f"# (no {COMMAND_FILE} in {folder})", "```", ""]
    if kind.startswith("sweep") and (progress := _sweep_progress(folder)):
        lines += [progress, ""]
    for t in present:
        lines += [(folder / t).read_text().strip(), ""]
    for f in figures:
        if (folder / f).is_file():
            images.mkdir(parents=True, exist_ok=True)
            target = images / f"{kind}-{f}"
            shutil.copyfile(folder / f, target)
            lines += [f"![{kind}: {f}]({target.relative_to(page.parent).as_posix()})", ""]
    lines += [f"**The paper.** {paper}", ""]
    return "\n".join(lines)


def report(folders: dict[str, str | Path], out: str | Path, notes: str | Path | None = None) -> Path:
    """Write the page `out` from `folders` (section kind -> output folder, in SECTIONS' order)."""
    out = Path(out)
    unknown = set(folders) - set(SECTIONS)
    if unknown:
        raise ReportError(f"unknown sections {sorted(unknown)}; expected some of {list(SECTIONS)}")
    if not folders:
        raise ReportError("no experiment folders given")
    images = out.parent / "img" / "results"
    parts = ["# Results", "",
             "Generated by `follower experiments report` from the experiments' output folders; every table and "
             "figure below was written by the command shown above it.", ""]
    if notes is not None:
        parts += [Path(notes).read_text().strip(), ""]
    parts += [section(kind, folders[kind], images, out) for kind in SECTIONS if kind in folders]
    out.parent.mkdir(parents=True, exist_ok=True)
    return write_text_atomic(out, "\n".join(parts).rstrip() + "\n")
