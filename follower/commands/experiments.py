"""`follower experiments ...`: the paper's experiments."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

from follower.commands.args import SEED, InputDir, InputFile, Number, OutputDir, OutputFile, add_force, count, seconds
from follower.experiments import COMMAND_FILE


R2_OUTPUTS = ("r2.md", "r2.json", "r2-details.json", "r2.png")
CLOSED_LOOP_OUTPUTS = ("closed_loop.md", "closed_loop.json", "trajectories.png")
SWEEP_PLOT_OUTPUTS = ("sweep.md", "r2_vs_size.png", "timeseries.png", "scatter.png", "frames.png")
ROBUSTNESS_OUTPUTS = ("robustness.md", "robustness.json", "robustness.png")
APPROACH_OUTPUTS = ("approach.md", "approach.json", "approach.png", "approach-90.png")


def _command_line(args) -> str:
    return "follower " + shlex.join(getattr(args, "argv", []))


def _record_command(args, folder) -> None:
    """Write the command line into the output folder, for `experiments report` to show beside the results."""
    (Path(folder) / COMMAND_FILE).write_text(_command_line(args) + "\n")


def register(sub) -> None:
    p = sub.add_parser("experiments", help="the paper's experiments (R² per variable, ...)")
    esub = p.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    r2 = esub.add_parser("r2", help="R² and RMSE per control variable for policies and the mean predictor")
    r2.add_argument("--data", required=True, type=InputFile(), help="dataset HDF5 file")
    r2.add_argument("--policies", nargs="+", required=True, type=InputDir(), help="policy folders, e.g. policies/a1 policies/a2")
    r2.add_argument("--split", choices=["test", "all"], default="test",
                    help="test: the file's test sessions; all: every session (data recorded separately)")
    r2.add_argument("--out", type=OutputDir(*R2_OUTPUTS, COMMAND_FILE), required=True, help="folder for r2.md, r2.json, r2.png")
    add_force(r2, "outputs in --out")
    r2.set_defaults(handler=_r2)
    cl = esub.add_parser("closed-loop", help="fly each policy through the daemon in the simulated world")
    cl.add_argument("--policies", nargs="+", required=True, type=InputDir(), help="policy folders")
    cl.add_argument("--seeds", nargs="+", type=SEED, default=[0, 1, 2])
    # Longer than the engage delay (follower.experiments.closed_loop.ENGAGE_AT), or nothing is measured.
    cl.add_argument("--seconds", type=seconds(1.0, 3600.0, above=False), default=48.0,
                    help="per flight (48: two cycles of the scripted user)")
    cl.add_argument("--standoff", nargs=2, type=Number(float, 0.5, 4.0, "m"), metavar=("MIN", "MAX"),
                    help="start each flight this far from the user, drawn per seed (default 1.5 m, where C holds it)")
    cl.add_argument("--out", type=OutputDir(*CLOSED_LOOP_OUTPUTS, COMMAND_FILE), required=True,
                    help="folder for closed_loop.md/.json, trajectories.png")
    add_force(cl, "outputs in --out")
    cl.set_defaults(handler=_closed_loop)

    _add_robustness(esub)

    sw = esub.add_parser("sweep", help="R² versus training-set size: train M1, M2, M3 on T frames, evaluate A1, A2, A3")
    sw.add_argument("--data", required=True, type=InputFile(), help="training dataset (e.g. data/synth-60.h5)")
    sw.add_argument("--test-data", required=True, type=InputFile(),
                    help="test file, every session evaluated (e.g. data/test-users.h5)")
    sw.add_argument("--out", required=True, type=OutputDir(),
                    help="results folder; the same command again resumes the sweep in it")
    sw.add_argument("--preset", choices=["paper", "quick"], default="quick")
    sw.add_argument("--sizes", nargs="+", type=count(1), help="training sizes T (default: the paper's eight)")
    sw.add_argument("--replicas", nargs="+", type=count(1),
                    help="replicas per size, one value for all or one per size (default: the preset's)")
    sw.add_argument("--seed", type=SEED, default=0, help="the sweep's seed: fixes every replica's subset and weights")
    sw.add_argument("--epochs-max", type=count(1, 10_000), help="epoch cap (default: the preset's)")
    sw.add_argument("--val-mode", choices=["frames", "sessions"], default="sessions")
    sw.add_argument("--val-sessions", type=count(1, 10_000), help="users held out for validation (default: the preset's)")
    sw.add_argument("--val-frames", type=count(1), default=13_000, help="validation frames (--val-mode frames)")
    sw.add_argument("--augment", choices=["none", "photometric"], default="photometric", help="for M1 and M2")
    sw.add_argument("--pose-head", choices=["cartesian", "polar"], default="polar",
                    help="M1's output encoding (default: the shipped recipe's; cartesian is the paper's)")
    sw.add_argument("--test-frames", type=count(1), help="evenly spaced test frames evaluated (default: the preset's)")
    sw.add_argument("--order", choices=["largest", "smallest"], default="largest",
                    help="which sizes start first: largest (a cluster's fastest) or smallest (a run stopped early on "
                         "a small machine has finished the most replicas)")
    sw.add_argument("--ray-address", help="an existing Ray cluster (default: a local Ray sized to this machine)")
    sw.add_argument("--no-ray", action="store_true", help="run the runs one after the other in this process")
    sw.add_argument("--workers", type=count(1, 4096), help="local Ray's cores (default: all of this machine's)")
    sw.set_defaults(handler=_sweep)

    sp = esub.add_parser("sweep-plot", help="figures of a sweep: R² vs T, a time series, scatter plots, frames")
    sp.add_argument("results", type=InputDir(), help="the sweep's results folder")
    sp.add_argument("--policies", nargs=3, type=InputDir(), metavar=("A1", "A2", "A3"),
                    help="policies for the time series, scatter and frames (default: the sweep's largest T, replica 0)")
    sp.add_argument("--test-data", type=InputFile(), help="default: the sweep's test file")
    sp.add_argument("--seed", type=SEED, default=0, help="chooses the aggressive segment and the frames")
    sp.add_argument("--out", type=OutputDir(*SWEEP_PLOT_OUTPUTS), help="default: the results folder")
    add_force(sp, "figures in --out")
    sp.set_defaults(handler=_sweep_plot)

    ap = esub.add_parser("approach", help="the paper's Figures 6 and 7: approach a still user from 90, 45, 0 degrees")
    ap.add_argument("--policies", nargs="+", required=True, type=InputDir(), help="policy folders (A1 A2 A3)")
    ap.add_argument("--angles", nargs="+", type=Number(float, -180.0, 180.0, "deg"), default=[90.0, 45.0, 0.0],
                    help="start angles from the user's facing direction")
    ap.add_argument("--runs", type=count(1, 100), default=5, help="flights at the first angle (1 at the others)")
    ap.add_argument("--seconds", type=seconds(1.0, 600.0, above=False), default=20.0, help="per flight")
    ap.add_argument("--user-seed", type=SEED, default=1_000_001, help="draws the user's look (not a dataset's)")
    ap.add_argument("--out", type=OutputDir(*APPROACH_OUTPUTS, COMMAND_FILE), required=True)
    add_force(ap, "outputs in --out")
    ap.set_defaults(handler=_approach)

    rp = esub.add_parser("report", help="docs/results.md from the experiments' output folders (tables, figures, commands)")
    rp.add_argument("--r2", type=InputDir(), help="an `experiments r2` output folder (the unseen-user test set)")
    rp.add_argument("--sweep", type=InputDir(), help="a sweep's results folder, after sweep-plot")
    rp.add_argument("--sweep-paper", type=InputDir(), help="a `sweep --preset paper` results folder, after sweep-plot "
                    "(reported as partial while it runs)")
    rp.add_argument("--closed-loop", type=InputDir(), help="an `experiments closed-loop` output folder")
    rp.add_argument("--approach", type=InputDir(), help="an `experiments approach` output folder")
    rp.add_argument("--robustness", type=InputDir(), help="an `experiments robustness evaluate` output folder")
    rp.add_argument("--notes", type=InputFile(), help="hand-written commentary (markdown), placed after the title")
    rp.add_argument("--out", type=OutputFile(), default="docs/results.md",
                    help="the page; its figures go to img/results/ beside it (default docs/results.md)")
    add_force(rp, "the page")
    rp.set_defaults(handler=_report)


def _add_robustness(esub) -> None:
    from follower.dataset import ROBUSTNESS_SEEDS

    rb = esub.add_parser("robustness", help="R² on far users, crowds, dark rooms and look-away, beside the standard test set")
    rsub = rb.add_subparsers(dest="action", metavar="ACTION", required=True)
    mk = rsub.add_parser("make", help="acquire the robustness sets a folder does not hold yet")
    mk.add_argument("--dir", type=OutputDir(), default="data", help="folder of the sets (default data)")
    mk.add_argument("--workers", type=count(1, 256), default=2)
    mk.set_defaults(handler=_robustness_make)
    ev = rsub.add_parser("evaluate", help="every policy on the standard set and each robustness set")
    ev.add_argument("--dir", type=InputDir(), default="data",
                    help="folder of the sets and of test-users.h5, the standard test set (default data)")
    ev.add_argument("--policies", nargs="+", required=True, type=InputDir(), help="policy folders, one per approach")
    ev.add_argument("--baseline-data", required=True, type=InputFile(),
                    help="training file the odometry-only linear fit is fitted on")
    ev.add_argument("--sets", nargs="+", choices=["standard", *ROBUSTNESS_SEEDS],
                    help="which sets (default: all)")
    ev.add_argument("--out", type=OutputDir(*ROBUSTNESS_OUTPUTS, COMMAND_FILE), required=True,
                    help="folder for robustness.md/.json/.png")
    add_force(ev, "outputs in --out")
    ev.set_defaults(handler=_robustness_evaluate)


def _r2(args) -> int:
    from follower.learn.evaluation import evaluate, table, write
    from follower.dataset import DatasetError
    from follower.policy.base import PolicyError
    from follower.policy.onnx import ModelError

    from follower.commands.learn import warn_unchecked

    try:
        warn_unchecked(args.data)
        # A progress bar only on a terminal: in a log it would wrap the one-line error in bar lines.
        ev = evaluate(args.data, args.policies, split_name=args.split, progress=sys.stderr.isatty())
    except (DatasetError, PolicyError, ModelError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    write(ev, args.out)
    _record_command(args, args.out)
    print(table(ev), end="")
    print(f"wrote {args.out / 'r2.md'}, {args.out / 'r2.json'}, {args.out / 'r2.png'}")
    return 0


def _robustness_make(args) -> int:
    from follower.dataset import DatasetError
    from follower.experiments.robustness import make
    from follower.sim.acquire import WorkerError

    try:
        for path in make(args.dir, workers=args.workers, progress=sys.stderr.isatty()):
            print(path)
    except (DatasetError, WorkerError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


def _robustness_evaluate(args) -> int:
    from follower.dataset import DatasetError
    from follower.experiments.robustness import below_paper, evaluate_sets, table, write
    from follower.policy.base import PolicyError
    from follower.policy.onnx import ModelError

    try:
        results = evaluate_sets(args.dir, args.policies, args.baseline_data, args.sets, progress=sys.stderr.isatty())
    except (DatasetError, PolicyError, ModelError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    write(results, args.out)
    _record_command(args, args.out)
    print(table(results), end="")
    below = below_paper(results)
    print(f"below the paper's R²: {len(below)}" + "".join(f"\n  {b}" for b in below))
    print(f"wrote {args.out / 'robustness.md'}, {args.out / 'robustness.json'}, {args.out / 'robustness.png'}")
    return 0


def _closed_loop(args) -> int:
    from follower.experiments.closed_loop import run, table
    from follower.policy.base import PolicyError
    from follower.policy.onnx import ModelError

    try:
        standoff = tuple(args.standoff) if args.standoff else None
        results = run(args.policies, args.seeds, args.seconds, args.out, progress=sys.stderr.isatty(), standoff=standoff)
    except (PolicyError, ModelError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    _record_command(args, args.out)
    print(table(results), end="")
    print(f"wrote {args.out / 'closed_loop.md'}, {args.out / 'closed_loop.json'}, {args.out / 'trajectories.png'}")
    return 0


def _sweep(args) -> int:
    from follower.experiments.sweep import PRESETS, SIZES, SweepConfig, SweepError, sweep, table_md
    from follower.dataset import DatasetError
    from follower.learn.export import ExportError
    from follower.learn.train import TrainError

    preset = PRESETS[args.preset]
    sizes = tuple(args.sizes or SIZES)
    if args.replicas:
        replicas = tuple(args.replicas) * (len(sizes) if len(args.replicas) == 1 else 1)
    elif args.sizes:  # the preset's count for each of the paper's sizes; 1 for others
        replicas = tuple(dict(zip(SIZES, preset.replicas)).get(t, 1) for t in sizes)
    else:
        replicas = preset.replicas
    if len(replicas) != len(sizes):
        print(f"error: {len(args.replicas)} replica counts for {len(sizes)} sizes: give one, or one per size",
              file=sys.stderr)
        return 2
    cfg = SweepConfig(data=str(args.data), test_data=str(args.test_data), out=str(args.out), sizes=sizes,
                      replicas=replicas, seed=args.seed, epochs_max=args.epochs_max or preset.epochs_max,
                      val_mode=args.val_mode, val_sessions=args.val_sessions or preset.val_sessions,
                      val_frames=args.val_frames, augment=args.augment, pose_head=args.pose_head,
                      test_frames=args.test_frames or preset.test_frames)
    try:
        results = sweep(cfg, ray_address=args.ray_address, use_ray=not args.no_ray, workers=args.workers,
                        progress=sys.stderr.isatty(), command=_command_line(args), order=args.order)
    except (SweepError, DatasetError, TrainError, ExportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(table_md(results), end="")
    print(f"results in {args.out}; figures: follower experiments sweep-plot {args.out}")
    return 0


def _sweep_plot(args) -> int:
    from follower.experiments.figures import FigureError, sweep_figures

    try:
        written = sweep_figures(args.results, args.out or args.results, policies=args.policies,
                                test_data=args.test_data, seed=args.seed)
    except FigureError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _approach(args) -> int:
    from follower.experiments.closed_loop import approach_table, run_approach
    from follower.policy.base import PolicyError
    from follower.policy.onnx import ModelError

    try:
        results = run_approach(args.policies, args.angles, args.runs, args.seconds, args.out,
                               user_seed=args.user_seed, progress=sys.stderr.isatty())
    except (PolicyError, ModelError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    _record_command(args, args.out)
    print(approach_table(results), end="")
    print(f"wrote {', '.join(str(args.out / n) for n in APPROACH_OUTPUTS)}")
    return 0


def _report(args) -> int:
    from follower.experiments.report import ReportError, report

    folders = {k: getattr(args, k) for k in ("r2", "robustness", "sweep", "sweep_paper", "closed_loop", "approach")
               if getattr(args, k)}
    try:
        page = report(folders, args.out, notes=args.notes)
    except ReportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {page}")
    return 0
