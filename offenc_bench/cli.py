"""The ``offenc-bench`` command line: ``run``, ``validate``, ``pretrain``, ``plugins``, ``routes``,
``report``.

Bad input (a suite error, an unknown plugin or scheme, a bad ``--set``, a missing data folder, a
checkpoint of another configuration) prints one message naming the file, the field and the fix, and
exits with status 2 before any work starts.
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

# Set before anything imports pygame or GitPython (through highway-env and rsl-rl): pygame's `dummy`
# video driver renders black frames, and GitPython refuses to import where no git binary is found.
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

from rich.console import Console  # noqa: E402
from rich.markup import escape  # noqa: E402
from rich.table import Table  # noqa: E402

from offenc_bench.console import log_console  # noqa: E402
from offenc_bench.plugins import PluginError, build_registry, get_registry, unknown_name_message  # noqa: E402
from offenc_bench.pretrain.checkpoints import CheckpointError  # noqa: E402
from offenc_bench.results.atomic import OutputError, check_output_file, check_output_folder  # noqa: E402
from offenc_bench.suite.errors import SuiteError
from offenc_bench.suite.overrides import apply_overrides, parse_overrides
from offenc_bench.suite.load import load_suite  # noqa: E402
from offenc_bench.usage import UsageError  # noqa: E402, F401 - raised by the handlers below; its old home

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what a shell reports for Ctrl-C
console = log_console()  # errors stay one line, progress lines whole in a log: greppable, copyable


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="offenc-bench",
        description="Score offline-trained video encoders x heads x RL algorithms on driving routes.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = commands.add_parser("run", help="run a suite: train every encoder x head x seed, write results",
                              description="Run every entry of a suite; finished runs are skipped.")
    run.add_argument("suite", type=Path, help="suite YAML file, e.g. suites/quick.yaml")
    run.add_argument("--out", type=Path, default=Path("runs"), help="results directory (default: runs)")
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                     help="override a suite field, e.g. --set budget.episodes=20 (YAML value; repeatable)")
    run.add_argument("--device", default="auto",
                     help="torch device for the encoder, heads and PPO: auto (default: cuda when there is a GPU, "
                          "else cpu), cpu, cuda, cuda:1, ...")
    run.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: all cores)")
    run.add_argument("--shard", default=None, metavar="I/N",
                     help="run only the I-th of N round-robin slices of the suite (e.g. a SLURM array task); "
                          "`report` merges the shard folders and refuses gaps and overlaps")
    run.add_argument("--executor", choices=("local", "ray"), default="local",
                     help="local (default): one run after another in this process; ray: every pretraining "
                          "and run a Ray task (pip install -e '.[ray]')")
    run.add_argument("--address", default=None,
                     help="Ray cluster address (e.g. ray://head:10001 or auto); default: start Ray on this machine")
    run.add_argument("--max-parallel", type=int, default=None, metavar="N",
                     help="Ray: at most N runs at once (default: as many as the cluster's resources allow)")
    run.add_argument("--cpus-per-run", type=float, default=None, metavar="C",
                     help="CPUs per run and per pretraining (overrides the suite's resources.cpus; default 1)")
    run.add_argument("--gpus-per-run", type=float, default=None, metavar="G",
                     help="GPUs per run, fractions allowed (overrides the suite's resources.gpus; default 0)")
    run.add_argument("--ray-results", choices=("shared", "driver"), default="shared",
                     help="Ray: shared (default): workers write into --out, which every node can reach; "
                          "driver: workers send their files back and this process writes them")
    run.add_argument("--num-cpus", type=int, default=None, metavar="N",
                     help="Ray started here (no --address): the CPUs it may use (default: all of this machine's)")
    run.add_argument("--max-retries", type=int, default=2, metavar="N",
                     help="Ray: retries of a task whose worker died (default 2)")

    plan = commands.add_parser("plan", help="the runs, pretrainings and resources of a suite, and its predicted "
                                            "wall time on given resources",
                               description="Time each distinct env and encoder here, then predict the suite's "
                                           "wall time on --gpus/--cpus/--nodes (default: the suite's "
                                           "compute_budget, else this machine).")
    plan.add_argument("suite", type=Path)
    plan.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    plan.add_argument("--gpus", type=int, default=None, help="GPUs per node")
    plan.add_argument("--cpus", type=int, default=None, help="CPU cores per node")
    plan.add_argument("--nodes", type=int, default=None, help="nodes")
    plan.add_argument("--cpus-per-run", type=float, default=None, metavar="C",
                      help="overrides the suite's resources.cpus")
    plan.add_argument("--gpus-per-run", type=float, default=None, metavar="G",
                      help="overrides the suite's resources.gpus")
    plan.add_argument("--gpu-tflops", type=float, default=None,
                      help="effective TFLOP/s of one GPU (default: --calibration's, else "
                           "offenc_bench.run.tools.plan.GPU_TFLOPS, an assumption)")
    plan.add_argument("--calibration", type=Path, default=None, metavar="FILE",
                      help="calibration.json that `smoke --out DIR` wrote on the machine to plan for: its measured "
                           "GPU rate and video codec cost replace the assumed ones")

    check = commands.add_parser("check-plugin", help="run the conformance checks on an installed plugin",
                                description="Check that the plugin(s) registered under NAME keep the "
                                            "contracts (offenc_bench.testing): what fails, and how to fix it.")
    check.add_argument("name", help="an encoder, head, env or algorithm name (offenc-bench plugins lists them)")
    check.add_argument("--set", dest="options", action="append", default=[], metavar="KEY=VALUE",
                       help="a build/make/train option (YAML value; repeatable), e.g. --set width=8")

    validate = commands.add_parser("validate", help="check a suite without running it",
                                   description="Validate a suite: schema, routes, plugin names, and one "
                                               "build of the env, every encoder and every head.")
    validate.add_argument("suite", type=Path)
    validate.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")

    pretrain = commands.add_parser(
        "pretrain", help="pretrain an encoder scheme on a video folder and write its checkpoint",
        description="Train an encoder offline with its scheme (moco, byol, vae, dpc, yolopv2, ...) and write "
                    "an encoder checkpoint for a suite's `checkpoint:`. Loss curves go next to it "
                    "(.losses.csv, .losses.png); an interrupted run resumes from its .state.pt.")
    pretrain.add_argument("--scheme", required=True, help="an encoder with a pretraining scheme, e.g. moco")
    pretrain.add_argument("--data", type=Path, required=True,
                          help="video folder: BDD100K layout, video files, frame folders, or a make-videos corpus")
    pretrain.add_argument("--out", type=Path, required=True, help="checkpoint to write, e.g. checkpoints/moco.pt")
    pretrain.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                          help="a loop option (steps, batch_size, lr, image_size, num_workers, augment.hue, ...), "
                               "a scheme option (temperature, beta, ...) or an encoder option (width, norm, ...; "
                               "write encoder.seed for the init seed); YAML value; repeatable")
    pretrain.add_argument("--steps", type=int, default=None, help="optimizer steps (same as --set steps=N)")
    pretrain.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    pretrain.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: all cores)")
    pretrain.add_argument("--restart", action="store_true",
                          help="ignore an earlier resume state and train from step 0, replacing OUT")

    videos = commands.add_parser(
        "make-videos", help="render a labelled driving-video corpus for pretraining",
        description="Drive our simulators with an autopilot and a camera whose look differs from the RL envs, "
                    "and write videos/*.mp4, labels/*.npz (drivable area, lane lines, vehicle boxes, probe "
                    "targets) and corpus.json.")
    from offenc_bench.data.corpus import add_arguments as add_video_arguments

    add_video_arguments(videos)

    export = commands.add_parser(
        "export-onnx", help="export an encoder checkpoint to ONNX (input clips, outputs fmap and, if it has one, proj)",
        description="Export an encoder checkpoint written by `offenc-bench pretrain` to an ONNX file with a "
                    "dynamic batch axis, input 'clips' and outputs 'fmap' and (with a learned projection) 'proj', normalisation inside.")
    export.add_argument("checkpoint", type=Path, help="encoder checkpoint (.pt) from `offenc-bench pretrain`")
    export.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    export.add_argument("--image-size", type=int, default=None,
                        help="input size in px (default: the size the checkpoint was trained at)")

    curve = commands.add_parser(
        "probe-curve", help="the linear probe of every pretraining snapshot of a checkpoint (budget evidence)",
        description="Probe each snapshot a pretraining with `snapshot_every` kept (<checkpoint>.step-NNNNNN.pt) "
                    "and the final checkpoint on one labelled corpus (an in-domain one for a pretraining "
                    "budget), and write <checkpoint>.probe-curve.csv and .png: mean R^2 per tap against steps, "
                    "with the feature diagnostics; says whether the curve has flattened.")
    curve.add_argument("checkpoint", type=Path, help="encoder checkpoint (.pt) whose pretraining kept snapshots")
    curve.add_argument("--data", type=Path, required=True, help="labelled corpus to probe on (make-videos / a suite's corpus)")
    curve.add_argument("--clips", type=int, default=512, help="training clips of the probe (default 512)")
    curve.add_argument("--image-size", type=int, default=None, help="clip size in px (default: the checkpoint's)")
    curve.add_argument("--frame-interval", type=float, default=0.1,
                       help="seconds between a clip's frames (default 0.1: the envs' step)")
    curve.add_argument("--targets", nargs="+", default=None,
                       help="the targets the mean R^2 counts (default all of them)")

    submit = commands.add_parser(
        "submit", help="check a third party's results and merge them into a published leaderboard",
        description="Check RESULTS (run directories written by `offenc-bench run`) against the leaderboard "
                    "in --leaderboard: valid and untampered result files, provenance, the same suite (config "
                    "minus encoder, head, seed), all seeds per entry, no run twice. Accepted runs are copied "
                    "into LEADERBOARD/submissions/NAME/ and the leaderboard's report is rebuilt.")
    submit.add_argument("results", type=Path, metavar="RESULTS", help="directory of run directories to submit")
    submit.add_argument("--leaderboard", type=Path, default=Path("leaderboard"),
                        help="the published leaderboard directory (default: leaderboard)")
    submit.add_argument("--name", default=None,
                        help="submission name (default: the RESULTS folder's name)")
    submit.add_argument("--replace", action="store_true", help="replace an earlier submission of this name")
    submit.add_argument("--check-only", action="store_true", help="check, but do not merge")

    report = commands.add_parser(
        "report", help="build leaderboard tables, figures and an offline HTML page from result files",
        description="Aggregate runs into OUT/leaderboard.md|csv|json, OUT/index.html (one file, works "
                    "offline) and OUT/figures/*.png|svg: the paper's view (median over seeds) and a robust "
                    "one (IQM with stratified-bootstrap CIs, probability of improvement). Runs of different "
                    "suites or schema versions, or with missing seeds, are refused unless --allow-mixed.")
    report.add_argument("runs", nargs="+", type=Path, metavar="RUNS",
                        help="run directories, suite output directories or result.json files "
                             "(searched recursively)")
    report.add_argument("--out", type=Path, required=True, help="directory to write the report into")
    report.add_argument("--allow-mixed", action="store_true",
                        help="put runs of different suites or schema versions, or with missing seeds, in one "
                             "table (the differences are written into the report)")
    report.add_argument("--threshold", type=float, default=0.0,
                        help="reward the smoothed curve must reach for 'episodes to reward >= T' "
                             "(default: 0)")
    report.add_argument("--resamples", type=int, default=2000,
                        help="bootstrap resamples for the confidence intervals (default: 2000)")
    report.add_argument("--seed", type=int, default=0, help="bootstrap random seed (default: 0)")

    verify = commands.add_parser(
        "verify", help="check this install: run a small fixed suite and compare it with the shipped reference",
        description="Run the packaged verify suite (random avg2d_s and the state control on the quick suite's "
                    "env, about a minute on 2 cores) into --out, read its results back through the report's "
                    "checks and compare each run's episodes, reward curve, events and route records with the "
                    "reference numbers shipped in the package, within the tolerances written there. Exit 0 on "
                    "PASS, 1 on FAIL. Finished runs in --out are reused, so a result file edited by hand fails.")
    verify.add_argument("--out", type=Path, default=Path("runs/verify"), help="results directory "
                        "(default: runs/verify)")
    verify.add_argument("--reference", type=Path, default=None,
                        help="reference numbers to compare with (default: the packaged reference.json)")
    verify.add_argument("--write-reference", type=Path, default=None, metavar="FILE",
                        help="write the reference from these results instead of comparing (maintainers)")

    smoke = commands.add_parser(
        "smoke", help="every stage once at a tiny size on a device: the first command on a new machine",
        description="Render a tiny corpus, pretrain every built-in scheme, compute the probe's references, "
                    "train, evaluate and probe a frozen run of each encoder, an end-to-end run and the state "
                    "control, and build the report, all at 32 px and width 8 on --device; each stage is "
                    "printed with its device and time. Exit 0 when every stage passed, 1 otherwise.")
    smoke.add_argument("--device", default="auto", help="torch device: auto (cuda when available, else cpu), "
                       "cpu, cuda, cuda:1, ... (default: auto)")
    smoke.add_argument("--out", type=Path, default=None, help="keep the stages' files (and smoke.json, the "
                       "table as data) here (default: a temporary folder, removed afterwards)")

    plugins = commands.add_parser("plugins", help="list installed plugins",
                                  description="List every registered encoder, head, env and algorithm.")
    plugins.add_argument("--json", action="store_true", help="print a JSON list instead of a table")

    routes = commands.add_parser(
        "routes", help="list the routes of a CARLA route file (ids, towns, lengths, turns; PNGs)",
        description="List every route of a CARLA route XML: id, town, waypoints, centre-line length, turns "
                    "and tightest radius. Any file in the CARLA leaderboard format works.")
    routes.add_argument("file", nargs="?", default="routes_training.xml",
                        help="a route XML path or a packaged name (default: routes_training.xml; "
                             "also packaged: routes_devtest.xml)")
    routes.add_argument("--png", type=Path, default=None, metavar="DIR",
                        help="also write one small top-down PNG per route into DIR (route-<id>.png)")
    routes.add_argument("--json", action="store_true", help="print a JSON list instead of a table")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The console script. Every warning prints as one readable line (ours: the message; another
    library's: its category, message and where it was raised), never with Python's source-line dump.
    Ctrl-C ends with one line and exit 130: finished runs are kept, and the same command resumes."""

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        text = " ".join(str(message).split())
        if not (issubclass(category, UserWarning) and "offenc_bench" in str(filename)):
            text = f"{category.__name__}: {text} ({Path(str(filename)).name}:{lineno})"
        console.print(f"[yellow]warning:[/] {escape(text)}", highlight=False)

    with warnings.catch_warnings():  # restores the previous hook on return
        warnings.showwarning = show
        try:
            return _main(argv)
        except KeyboardInterrupt:
            console.print("[red]interrupted[/]; rerun the same command to resume (finished work is kept)",
                          highlight=False)
            return EXIT_INTERRUPTED


def _main(argv: Sequence[str] | None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "plugins":  # the one command that must work when plugins clash: it diagnoses them
        return _plugins(build_registry(strict=False), args.json)
    try:
        registry = get_registry()
    except PluginError as err:
        console.print(f"[red]error:[/] {escape(str(err))} (`offenc-bench plugins` lists what is installed)",
                      highlight=False)
        return EXIT_USAGE
    for failure in registry.failures:
        console.print(f"[yellow]warning:[/] plugin {failure.plugin!r} from {failure.distribution} "
                      f"failed to load: {escape(str(failure.error))}", highlight=False)
    try:
        _check_outputs(args)  # before any work: a run must not train for an hour, then fail to save
        if args.command == "plugins":
            return _plugins(registry, args.json)
        if args.command == "routes":
            return _routes(args)
        if args.command == "validate":
            return _validate(registry, args)
        if args.command == "check-plugin":
            return _check_plugin(registry, args)
        if args.command == "plan":
            from offenc_bench.run.tools.plan_cli import plan_command

            return plan_command(registry, args, console)
        if args.command == "pretrain":
            return _pretrain(registry, args)
        if args.command == "make-videos":
            from offenc_bench.data.corpus import run_from_args

            return run_from_args(args)
        if args.command == "export-onnx":
            return _export_onnx(registry, args)
        if args.command == "probe-curve":
            from offenc_bench.run.probe.curve import command as probe_curve_command

            return probe_curve_command(registry, args)
        if args.command == "report":
            return _report(args)
        if args.command == "submit":
            return _submit(args)
        if args.command == "verify":
            return _verify(registry, args)
        if args.command == "smoke":
            return _smoke(registry, args)
        return _run(registry, args)
    except (SuiteError, UsageError, CheckpointError, OutputError) as err:
        console.print(f"[red]error:[/] {escape(str(err))}", highlight=False)
        return EXIT_USAGE


#: the output each command writes: a folder, or a file
_OUTPUT_FOLDERS = {"run": "out", "verify": "out", "smoke": "out", "report": "out", "make-videos": "out", "submit": "leaderboard"}
_OUTPUT_FILES = {"pretrain": "out", "export-onnx": "out"}


def _check_outputs(args: argparse.Namespace) -> None:
    """Raise :class:`OutputError` when the command's output location cannot be written."""
    if getattr(args, "check_only", False):
        return
    folder = _OUTPUT_FOLDERS.get(args.command)
    if folder and getattr(args, folder, None) is not None:
        check_output_folder(getattr(args, folder), f"--{folder}")
    file = _OUTPUT_FILES.get(args.command)
    if file and getattr(args, file, None) is not None:
        check_output_file(getattr(args, file), f"--{file}")


def _export_onnx(registry, args) -> int:
    from offenc_bench.pretrain.checkpoints import read_encoder_checkpoint
    from offenc_bench.pretrain.onnx_io import export_encoder, load_onnx_encoder

    meta = read_encoder_checkpoint(args.checkpoint)
    scheme = meta["scheme"]
    if scheme not in registry.entries["encoder"]:
        raise UsageError(f"{args.checkpoint}: written by scheme {scheme!r}, which no installed plugin provides "
                         f"(installed encoders: {', '.join(registry.names('encoder'))})")
    encoder = registry.get("encoder", scheme).build(checkpoint=str(args.checkpoint))
    image_size = args.image_size or int(meta.get("config", {}).get("image_size") or 0)
    if image_size <= 0:
        raise UsageError(f"{args.checkpoint}: the checkpoint does not record its image size; pass --image-size")
    export_encoder(encoder, args.out, image_size,
                   metadata={"encoder": scheme, "checkpoint": args.checkpoint.name})
    # Check the file against torch once, so a broken export fails here and not in someone's suite.
    import torch

    clips = torch.rand(2, 3, 4, image_size, image_size, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        expected = encoder.eval()(clips)
    got = load_onnx_encoder(args.out)(clips)
    diff = max((got[k] - expected[k]).abs().max().item() for k in expected)
    print(f"wrote {args.out} ({scheme}, {image_size} px, opset 17, dynamic batch); "
          f"max |onnxruntime - torch| = {diff:.2e}")
    return 0


def _routes(args) -> int:
    from offenc_bench.suite.route_listing import list_routes
    from offenc_bench.suite.routes import RouteFileError, load_routes, resolve_route_file

    try:
        path = resolve_route_file(args.file)
        rows = list_routes(load_routes(path), png_dir=args.png)
    except RouteFileError as err:
        raise UsageError(str(err)) from None
    if args.json:
        print(json.dumps({"file": str(path), "routes": [r.as_dict() for r in rows]}, indent=2))
        return 0
    table = Table(title=f"{path.name}: {len(rows)} routes", caption=str(path))
    for column in ("id", "town", "waypoints", "length m", "turns L/R", "turned deg", "min radius m"):
        table.add_column(column, justify="left" if column in ("id", "town") else "right")
    for r in rows:
        table.add_row(r.route_id, r.town, str(r.waypoints), f"{r.length_m:.0f}", f"{r.left_turns}/{r.right_turns}",
                      f"{r.total_turn_deg:.0f}", f"{r.min_radius_m:.1f}" if r.min_radius_m != float("inf") else "-")
    Console().print(table)
    if args.png is not None:
        print(f"wrote {len(rows)} PNGs to {args.png}")
    return 0


def _plugins(registry, as_json: bool) -> int:
    """What is installed, what failed to load and which names clash; exit 1 when anything is broken (a
    clash stops every other command, so this one names both sides)."""
    entries = registry.all()
    if as_json:
        print(json.dumps({
            "plugins": [{"name": e.name, "kind": e.kind, "distribution": e.distribution, "version": e.version,
                         "plugin": e.plugin, "description": e.spec.description} for e in entries],
            "failed": [{"plugin": f.plugin, "distribution": f.distribution, "error": f.error}
                       for f in registry.failures],
            "conflicts": list(registry.conflicts),
        }, indent=2))
        return 1 if registry.failures or registry.conflicts else 0
    table = Table(title="offenc-bench plugins")
    for column in ("kind", "name", "description", "distribution", "version"):
        table.add_column(column)
    for e in entries:
        table.add_row(e.kind, e.name, e.spec.description, e.distribution, e.version)
    Console().print(table)
    for failure in registry.failures:
        console.print(f"[red]failed:[/] plugin {failure.plugin!r} from {failure.distribution}: "
                      f"{escape(failure.error)}", highlight=False)
    for conflict in registry.conflicts:
        console.print(f"[red]conflict:[/] {escape(conflict)}", highlight=False)
    return 1 if registry.failures or registry.conflicts else 0


def _validate(registry, args) -> int:
    from offenc_bench.run.preflight import check_suite
    from offenc_bench.suite.corpus import block_is_rendered, corpus_dirs

    suite = load_suite(args.suite, args.overrides, registry)
    found = check_suite(suite, registry)
    runs = suite.runs()
    c = suite.config
    cells = sum(not r.control for r in runs) // len(c.seeds)  # the matrix; controls are rows of their own
    left_out = len(c.encoders) * len(c.heads) - cells
    pairs = f"{len(c.encoders)} encoders x {len(c.heads)} heads"
    pairs = f"({pairs} - {left_out} excluded pairs)" if left_out else pairs
    controls = f" + {len(c.controls)} control{'s' if len(c.controls) != 1 else ''}" if c.controls else ""
    print(f"{args.suite}: valid suite {c.suite!r}: {len(runs)} runs ({pairs}{controls} x {len(c.seeds)} seeds) "
          f"on {c.env.name}, routes "
          f"{', '.join(suite.config.routes.ids)}")
    print(f"  frame {tuple(found['frame_shape'])}")
    for name, shapes in found["encoders"].items():
        print(f"  encoder {name}: " + ", ".join(f"{k} {tuple(v)}" for k, v in shapes.items()))
    for index, (corpus, folder) in enumerate(zip(suite.config.corpora, corpus_dirs(suite))):
        state = "rendered" if block_is_rendered(suite, index) else "not rendered yet: `run` renders it first"
        kind = "in-domain" if corpus.in_domain else "transfer"
        print(f"  corpus {folder}: {corpus.hours:g} h at {corpus.image_size} px from {corpus.env}, {kind} "
              f"({state})")
    for name, block in found["pretrain"].items():
        videos = f"{block['videos']} videos" if block["videos"] is not None else "the suite's corpus"
        print(f"  pretrain {name}: {block['steps']} steps at {block['image_size']} px on {block['data']} "
              f"({videos}) -> OUT/checkpoints/{block['checkpoint']}")
    return 0


def _pretrain_inputs(spec, overrides: list[str], steps: int | None) -> tuple[dict, dict]:
    """Split ``--set`` values into encoder options and the loop + scheme settings of a pretrain block.

    Loop and scheme names go to the settings; ``encoder.KEY`` and every other name to the encoder,
    whose ``build`` rejects what it does not know.
    """
    from offenc_bench.pretrain.config import LOOP_FIELDS

    values = apply_overrides({}, parse_overrides(overrides))
    encoder = values.pop("encoder", {})
    if not isinstance(encoder, dict):
        raise UsageError("--set encoder.KEY=VALUE sets one encoder option, e.g. --set encoder.seed=1")
    settings = {}
    for key, value in values.items():
        (settings if key in LOOP_FIELDS or key in spec.pretrain.defaults else encoder)[key] = value
    if steps is not None:
        settings["steps"] = steps
    return encoder, settings


def _pretrain(registry, args) -> int:
    import torch

    from offenc_bench.pretrain.config import LOOP_FIELDS, OptionError
    from offenc_bench.pretrain.plan import plan_pretraining, run_plan

    schemes = [n for n in registry.names("encoder") if registry.get("encoder", n).pretrain is not None]
    if args.scheme not in schemes:
        if args.scheme in registry.entries["encoder"]:
            raise UsageError(f"--scheme {args.scheme}: encoder {args.scheme!r} is not pretrained offline "
                             f"(schemes: {', '.join(schemes)})")
        raise UsageError(f"--scheme: {unknown_name_message('pretraining scheme', args.scheme, schemes)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    spec = registry.get("encoder", args.scheme)
    encoder_options, settings = _pretrain_inputs(spec, args.overrides, args.steps)
    try:
        plan = plan_pretraining(spec, args.data, encoder_options, settings, args.device)
    except OptionError as err:
        flag = "--data" if err.key == "data" else f"--set {err.key}" if err.key else "--set"
        raise UsageError(f"{flag}: {err}") from None
    except (ValueError, TypeError) as err:
        # A name that is neither a loop nor a scheme option went to the encoder, which refused it: it is
        # most often a misspelt loop or scheme option, so suggest the closest of those as well.
        known = [*LOOP_FIELDS, *spec.pretrain.defaults]
        bad = next((k for k in encoder_options if repr(k) in str(err)), None)
        close = difflib.get_close_matches(bad, known, n=1) if bad else []
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise UsageError(
            f"--set {bad or ''}: encoder {args.scheme!r}: {err}{hint} (loop options: {', '.join(LOOP_FIELDS)}; "
            f"{args.scheme} options: {', '.join(spec.pretrain.defaults)})"
        ) from None
    from offenc_bench.data.clips import NoUsableVideoError, worker_error_message

    try:
        out = run_plan(plan, args.out, resume=not args.restart, console=console)
    except NoUsableVideoError as err:  # frames that scanned fine failed while training (files changed)
        raise UsageError(f"--data {args.data}: {worker_error_message(err)} (steps up to the last resume "
                         "state are kept; rerun to resume)") from None
    except FloatingPointError as err:
        console.print(f"[red]error:[/] {escape(str(err))}", highlight=False)
        return 1
    summary = torch.load(out, map_location="cpu", weights_only=True).get("summary", {})
    print(f"{out}: {args.scheme} encoder, {plan.config.steps} steps; loss {summary.get('loss_start', float('nan')):.4g}"
          f" -> {summary.get('loss_end', float('nan')):.4g}; {summary.get('clips_per_s', float('nan')):.1f} clips/s "
          f"on {summary.get('device', '?')}")
    print(f"  curves: {out.with_name(out.stem + '.losses.csv')}, {out.with_name(out.stem + '.losses.png')}")
    return 0


def _smoke(registry, args) -> int:
    import dataclasses

    import torch

    from offenc_bench.pretrain.loop import resolve_device
    from offenc_bench.run.identity import write_atomic
    from offenc_bench.run.tools.smoke import smoke, stage_table

    try:
        device = str(resolve_device(args.device))
    except ValueError as err:
        raise UsageError(f"--device {args.device}: {err}") from None
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"--device {args.device}: torch sees no CUDA device here (torch {torch.__version__})")
    stages = smoke(registry, device, args.out, console)
    Console(width=max(Console().width, 120)).print(stage_table(stages))
    if args.out is not None:
        write_atomic(args.out / "smoke.json", json.dumps([dataclasses.asdict(s) for s in stages], indent=2) + "\n")
    failed = [s for s in stages if not s.passed]
    verdict = "[green]smoke: PASS[/]" if not failed else f"[red]smoke: FAIL[/] ({len(failed)} of {len(stages)} stages)"
    console.print(f"{verdict} on {stages[0].device if stages else device}", highlight=False)
    return 0 if not failed else 1


def _verify(registry, args) -> int:
    from offenc_bench.report.load import ReportError
    from offenc_bench.results.document import process_commit
    from offenc_bench.run.execution.suite_runner import run_suite
    from offenc_bench.run.identity import write_atomic
    from offenc_bench.run.tools.verify import (
        SUITE_RESOURCE,
        compare,
        format_checks,
        load_measured,
        load_reference,
        packaged,
        reference_document,
    )

    suite = load_suite(packaged(SUITE_RESOURCE), (), registry)
    try:
        run_suite(suite, registry, args.out)  # finished runs are reread, digest checked
        measured = load_measured(args.out / suite.config.suite)
    except (ReportError, ValueError) as err:
        console.print(f"[red]verify: FAIL[/]: {escape(str(err))}", highlight=False)
        return 1
    if args.write_reference is not None:
        write_atomic(args.write_reference, json.dumps(reference_document(measured, process_commit()), indent=2) + "\n")
        print(f"wrote the verify reference of {len(measured)} runs to {args.write_reference}")
        return 0
    try:
        reference = load_reference(args.reference)
    except ValueError as err:
        raise UsageError(str(err)) from None
    checks = compare(reference, measured)
    for line in format_checks(checks):
        print(line)
    failed = [c for c in checks if not c.passed]
    source = f"reference of commit {reference.get('commit') or 'unknown'}"
    if failed:
        console.print(f"[red]verify: FAIL[/]: {len(failed)} of {len(checks)} numbers differ from the {source} "
                      "beyond their tolerance (lines marked FAIL)", highlight=False)
        return 1
    equal = sum(c.reference == c.measured for c in checks)
    how = ("every one equal to it: this install computes the reference's path" if equal == len(checks) else
           f"{equal} equal to it, {len(checks) - equal} not (another CPU type rounds floats differently and "
           "takes another path, which the tolerances absorb)")
    console.print(f"[green]verify: PASS[/]: {len(checks)} numbers within tolerance of the {source}; {how}",
                  highlight=False)
    return 0


def _report(args) -> int:
    from offenc_bench.report.build import ReportError, Settings, build_report

    if args.resamples < 100:
        raise UsageError(f"--resamples {args.resamples}: use at least 100 bootstrap resamples (default 2000)")
    try:
        settings = Settings(threshold=args.threshold, resamples=args.resamples, seed=args.seed)
        report = build_report(args.runs, args.out, allow_mixed=args.allow_mixed, settings=settings)
    except ReportError as err:  # imported lazily (matplotlib), so main() cannot name it
        raise UsageError(str(err)) from None
    for issue in report.issues:
        console.print(f"[yellow]warning:[/] mixed input accepted (--allow-mixed): {escape(issue.message)}",
                      highlight=False)
    for warning in report.warnings:
        console.print(f"[red]warning:[/] {escape(warning)}", highlight=False)
    for verdict in report.verdicts:
        colour = {True: "green", False: "red", None: "yellow"}[verdict.valid]
        console.print(f"[{colour}]board:[/] {escape(verdict.text)}", highlight=False)
    runs = sum(len(e.runs) for e in report.entries)
    print(f"{args.out}: {len(report.entries)} entries from {runs} runs; leaderboard.md, leaderboard.csv, "
          f"leaderboard.json, index.html, {len(report.figures)} figures (PNG + SVG) in {args.out / 'figures'}")
    return 0


def _submit(args) -> int:
    from offenc_bench.report.build import ReportError
    from offenc_bench.report.submit import SubmissionError, check_submission, merge_submission

    try:
        submission = check_submission(args.results, args.leaderboard, args.name, args.replace)
        entries = sorted({(r.data["encoder"], r.data["head"]) for r in submission.runs})
        print(f"{args.results}: {len(submission.runs)} runs of {len(entries)} entries pass the checks against "
              f"{len(submission.published)} published runs")
        if args.check_only:
            return 0
        target = merge_submission(submission, args.leaderboard)
    except (SubmissionError, ReportError) as err:  # imported lazily, so main() cannot name them
        raise UsageError(str(err)) from None
    print(f"merged into {target}; report rebuilt in {args.leaderboard} (index.html, leaderboard.md)")
    return 0


def _check_plugin(registry, args) -> int:
    import yaml

    from offenc_bench import testing

    kinds = [kind for kind in ("encoder", "head", "env", "algorithm") if args.name in registry.entries[kind]]
    if not kinds:
        raise UsageError(unknown_name_message("plugin", args.name, sorted(
            {n for kind in ("encoder", "head", "env", "algorithm") for n in registry.names(kind)})))
    options = {}
    for item in args.options:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UsageError(f"--set {item!r}: write KEY=VALUE, e.g. --set width=8")
        options[key.strip()] = yaml.safe_load(value)
    checks = {"encoder": lambda spec: testing.check_encoder(spec, options or None),
              "head": testing.check_head,
              "env": lambda spec: testing.check_env(spec, options or None),
              "algorithm": lambda spec: testing.check_algorithm(spec, options or None)}
    failed = 0
    for kind in kinds:
        spec = registry.get(kind, args.name)
        problems = checks[kind](spec)
        failed += len(problems)
        if problems:
            console.print(f"[red]FAIL[/] {kind} {args.name}: {len(problems)} problem(s)", highlight=False)
            for problem in problems:
                console.print(f"  - {escape(problem.what)}\n    fix: {escape(problem.fix)}", highlight=False)
        else:
            console.print(f"[green]PASS[/] {kind} {args.name}: keeps the {kind} contract", highlight=False)
    return 1 if failed else 0


def _run(registry, args) -> int:
    import torch

    from offenc_bench.results.shards import parse_shard
    from offenc_bench.run.execution.ray_executor import RayClusterError, RayUnavailableError
    from offenc_bench.run.execution.suite_runner import RunsFailedError, run_suite

    try:
        shard = parse_shard(args.shard) if args.shard is not None else None
    except ValueError as err:
        raise UsageError(str(err)) from None
    from offenc_bench.pretrain.config import OptionError
    from offenc_bench.pretrain.loop import resolve_device

    try:
        device = str(resolve_device(args.device))
    except OptionError as err:
        raise UsageError(f"--device {args.device}: {err}") from None
    if args.executor == "ray":  # a cluster's workers do not start in this directory: every path absolute
        args.suite, args.out = args.suite.resolve(), args.out.resolve()
    suite = load_suite(args.suite, args.overrides, registry)
    ray = None
    if args.executor == "ray":
        from offenc_bench.run.execution.ray_executor import RayOptions

        if args.max_parallel is not None and args.max_parallel < 1:
            raise UsageError(f"--max-parallel {args.max_parallel}: must be at least 1")
        if args.max_retries < 0:
            raise UsageError(f"--max-retries {args.max_retries}: must be 0 or more")
        if args.num_cpus is not None and args.num_cpus < 1:
            raise UsageError(f"--num-cpus {args.num_cpus}: must be at least 1")
        if args.address is not None and args.num_cpus is not None:
            raise UsageError("--num-cpus sizes a Ray started here; with --address the cluster has its own CPUs")
        if args.gpus_per_run is not None and args.gpus_per_run < 0:
            raise UsageError(f"--gpus-per-run {args.gpus_per_run}: must be 0 or more")
        ray = RayOptions(address=args.address, max_parallel=args.max_parallel, cpus=args.cpus_per_run,
                         gpus=args.gpus_per_run, results=args.ray_results, max_retries=args.max_retries,
                         num_cpus=args.num_cpus)
        device = args.device  # resolved by each worker: `auto` is cuda only where the task holds a GPU
    elif (any(v is not None for v in (args.address, args.max_parallel, args.gpus_per_run, args.num_cpus))
          or args.ray_results != "shared"):
        raise UsageError("--address, --max-parallel, --gpus-per-run, --num-cpus and --ray-results need "
                         "--executor ray")
    if args.cpus_per_run is not None and args.cpus_per_run <= 0:
        raise UsageError(f"--cpus-per-run {args.cpus_per_run}: must be more than 0")
    threads = args.threads or (max(1, int(args.cpus_per_run)) if args.cpus_per_run else None)
    if threads and ray is None:
        torch.set_num_threads(threads)
    from offenc_bench.data.clips import NoUsableVideoError, worker_error_message

    try:
        run_suite(suite, registry, args.out, device=device, console=console, shard=shard, ray=ray,
                  threads=threads)
    except RayUnavailableError as err:
        raise UsageError(str(err)) from None
    except NoUsableVideoError as err:  # frames that scanned fine failed while pretraining
        raise UsageError(f"{args.suite}: pretraining data: {worker_error_message(err)}") from None
    except (RunsFailedError, RayClusterError) as err:
        console.print(f"[red]error:[/] {escape(str(err))}", highlight=False)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
