"""`hapticjax <verb>`: argument parsing and exit codes only; the work lives in the library modules.

Exit status: 0 success, 2 bad input (one line on stderr, nothing written), 1 a failure while running.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXIT_BAD_INPUT = 2


class UsageError(Exception):
    """Bad input: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like every other bad input
        raise UsageError(message)


def _objects(spec: str):
    from hapticjax.world.objects import ObjectSetError, load_object_set  # noqa: PLC0415

    try:
        return load_object_set(spec)
    except ObjectSetError as e:
        raise UsageError(str(e)) from None


def _grid(value: str):
    """G (that many cells per glance parameter) or cells per axis, GX,GY or GX,GY,GPHI (mesh sets;
    GPHI = 1: the plain x, y table)."""
    from hapticjax.config import GRID_LIMIT  # noqa: PLC0415

    parts = value.split(",")
    try:
        cells = [int(v) for v in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"grid must be an integer or cells per axis (31,31,9), got {value!r}") from None
    if len(cells) > 3:
        raise argparse.ArgumentTypeError(f"grid: at most 3 glance parameters (x, y, phi), got {value!r}")
    for i, g in enumerate(cells):
        if not (1 if i == 2 else 2) <= g <= GRID_LIMIT:
            raise argparse.ArgumentTypeError(f"grid must be >= {1 if i == 2 else 2} and <= {GRID_LIMIT} "
                                             f"(the table holds K x grid^2 glances), got {g}")
    return cells[0] if len(cells) == 1 else tuple(cells)


def _table_grid(value: str) -> int:
    return 0 if value.strip() == "0" else _grid(value)


# The learner's exploration and curriculum options (docs/method.md): `hapticjax train` and every
# experiment script take them (add_glance_exploration_args) and pass them to make_config under these names.
GLANCE_EXPLORATION_OPTIONS = ("sigma_min", "state_sigma", "glance_entropy_coef", "glance_entropy_cap",
                              "glance_grid", "glance_barrier_coef", "b_start", "b_ramp", "reg_b_ref", "reg_final", "sigma_final", "mixture_temp_final", "adv_norm",
                              "preset")


def _preset(value: str) -> str:
    from hapticjax.config import PRESETS  # noqa: PLC0415

    if value not in PRESETS:
        raise argparse.ArgumentTypeError(f"unknown preset {value!r}; use one of {', '.join(PRESETS)}")
    return value


def add_glance_exploration_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", type=_preset, default=None,
                   help="'paper': the paper's literal method (every deviation undone); 'default' (the default)")
    p.add_argument("--glance-grid", type=int, default=None,
                   help="k > 0: the glance is a mixture of k^2 Gaussians started on a k x k grid (0: one Gaussian)")
    p.add_argument("--glance-barrier-coef", type=float, default=None,
                   help="log-barrier bonus on the mixture's component choice (keeps every region explored)")
    p.add_argument("--b-start", type=float, default=None,
                   help="b curriculum: train from this b up to --b (0: none)")
    p.add_argument("--b-ramp", type=float, default=None,
                   help="fraction of the epochs the b curriculum ramps over (default 0.5)")
    p.add_argument("--reg-b-ref", type=float, default=None,
                   help="below this b the decision entropy and log-barrier bonuses shrink in proportion to b "
                        "(0: constant)")
    p.add_argument("--reg-final", type=float, default=None,
                   help="the exploration bonuses decay on the lr's cosine to this fraction by the last update "
                        "(1: constant)")
    p.add_argument("--sigma-final", type=float, default=None,
                   help="cap the glance std, falling on the lr's cosine from the initial sigma to this value by the "
                        "last update ([-1, 1] glance units; default 0: no cap)")
    p.add_argument("--mixture-temp-final", type=float, default=None,
                   help="training draws the mixture glance's component at a temperature falling on the lr's cosine "
                        "from 1 to this value by the last update (default: 0.1 where the object is shifted at random, "
                        "the mesh sets' default, with a mixture glance; else 1, the model's own distribution)")
    p.add_argument("--adv-norm", action=argparse.BooleanOptionalAction, default=None,
                   help="normalize the policy gradient's advantages per update (mean 0, std 1; the default; "
                        "--no-adv-norm: the paper's raw advantages)")
    p.add_argument("--sigma-min", type=float, default=None,
                   help="floor of the glance std in [-1, 1] glance units (default 0: the paper's free ln sigma)")
    p.add_argument("--state-sigma", action="store_const", const=True, default=None,
                   help="a state-dependent glance std (a head adds to ln sigma; the paper's is state-independent)")
    p.add_argument("--glance-entropy-coef", type=float, default=None,
                   help="glance Gaussian entropy bonus per executed glance (default 0, the paper's)")
    p.add_argument("--glance-entropy-cap", type=float, default=None,
                   help="sigma above which the glance entropy bonus stops pushing (default 0.5)")


def _writable_parent(path: Path, what: str) -> None:
    """Check, before any work, that a file can be written at `path`: its directory exists and a file can
    be created in it (a probe created and removed; permission bits alone say nothing for root, nor for
    /proc, /sys or a read-only mount)."""
    import tempfile  # noqa: PLC0415

    parent = path.resolve().parent
    if not parent.exists():
        raise UsageError(f"{what} {path}: directory {parent} does not exist")
    if not parent.is_dir():
        raise UsageError(f"{what} {path}: {parent} is not a directory")
    if path.is_dir():
        raise UsageError(f"{what} {path}: is a directory, expected a file name")
    try:
        tempfile.NamedTemporaryFile(dir=parent, prefix=".hapticjax-probe-").close()
    except OSError as e:
        raise UsageError(f"{what} {path}: directory {parent} is not writable ({e.strerror})") from None


# ------------------------------------------------------------------------------------------ verbs


def cmd_build_table(args) -> int:
    from hapticjax import table  # noqa: PLC0415

    objects = _objects(args.objects)
    args.grid = table.default_grid(objects) if args.grid is None else args.grid
    if args.export:
        _writable_parent(Path(args.export), "--export")
    try:
        directory = Path(args.cache) if args.cache else table.cache_dir()
        table.check_cache_dir(directory)
    except table.TableError as e:
        raise UsageError(str(e)) from None
    try:
        table.validate_grid(args.grid, objects)
        table.table_backend(objects, args.backend)   # a bad $HAPTICJAX_TABLE_BACKEND: one line, exit 2
    except table.TableError as e:
        raise UsageError(str(e)) from None
    arrays, path, built = table.load_or_build_arrays(objects, args.grid, progress=not args.quiet,
                                                     directory=directory, rebuild=args.rebuild,
                                                     backend=args.backend)
    if args.export:
        table.export_npz(arrays, Path(args.export))
    info = {"objects": objects.name, "grid": args.grid, "cache": str(path), "built": built,
            "backend": table.backend_of(path), "digest": table.table_digest(arrays["pressure"], arrays["pose"]),
            "pressure": list(arrays["pressure"].shape), "pose": list(arrays["pose"].shape)}
    if args.export:
        info["export"] = str(args.export)
    print(json.dumps(info))
    return 0


def cmd_render(args) -> int:
    from hapticjax import render  # noqa: PLC0415 - sets MUJOCO_GL before mujoco is imported

    objects = _objects(args.objects)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory")
    if args.grid is not None and objects.kind != "mesh":
        raise UsageError(f"--grid: only a mesh set's atlas is on a grid (the {objects.kind} atlas uses fixed glances)")
    try:
        paths = render.render_all(objects, out, grid=args.grid, progress=not args.quiet)
    except render.RenderError as e:
        print(f"hapticjax: error: {e}", file=sys.stderr)
        return 1
    for p in paths:
        print(p)
    return 0


def cmd_bench_table(args) -> int:
    from hapticjax import bench_table, table  # noqa: PLC0415

    objects = _objects(args.objects)
    try:
        table.validate_grid(args.grid, objects)
    except table.TableError as e:
        raise UsageError(str(e)) from None
    per_object = False if args.mesh_pool else None
    print(json.dumps(bench_table.bench(objects, args.grid, chunk=args.chunk, per_object=per_object),
                     indent=None if args.json else 2))
    return 0


def _csv(kind):
    def parse(value: str):
        try:
            items = tuple(kind(v) for v in value.split(",") if v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {value!r}") from None
        if not items:
            raise argparse.ArgumentTypeError("expected at least one value")
        return items
    return parse


def cmd_bench(args) -> int:
    from hapticjax import bench  # noqa: PLC0415
    from hapticjax.bench_table import bench as bench_table  # noqa: PLC0415
    from hapticjax.config import ROLLOUTS, SEQ_MODELS, ConfigError, make_config  # noqa: PLC0415
    from hapticjax.run import RunDirError, open_run  # noqa: PLC0415
    from hapticjax.table import load_or_build_table  # noqa: PLC0415

    for s in args.seq or ():
        if s not in SEQ_MODELS:
            raise UsageError(f"--seq: unknown sequence model {s!r}; use {', '.join(SEQ_MODELS)}")
    for r in args.rollout:
        if r not in ROLLOUTS:
            raise UsageError(f"--rollout: unknown rollout {r!r}; use {', '.join(ROLLOUTS)}")
    if min(args.batch) < 1 or args.updates < 1 or args.repeats < 1:
        raise UsageError("--batch, --updates and --repeats must be >= 1")
    if args.pretrain_sequences is not None and (args.params != "pretrained" or args.pretrain_sequences < 1):
        raise UsageError("--pretrain-sequences: needs --params pretrained and a count >= 1")
    params, base = args.params, None
    if params not in bench.PARAM_SOURCES:   # a trained run: the bench runs its config (model, env, options)
        try:
            params = open_run(args.params)
        except RunDirError as e:
            raise UsageError(f"--params: {e} (use {', '.join(bench.PARAM_SOURCES)} or a run directory)") from None
        base = params.config
        for opt, asked, trained in (("--seq", args.seq and ",".join(args.seq), base.model.seq),
                                    ("--objects", args.objects, base.env.objects), ("--grid", args.grid, base.env.grid)):
            if asked is not None and asked != trained:
                raise UsageError(f"--params {args.params}: the run was trained with {opt} {trained}, not {asked}")
        args.seq, args.objects, args.grid = (base.model.seq,), base.env.objects, base.env.grid
    args.seq = args.seq or ("lstm", "transformer")
    args.objects = args.objects or "composite"
    args.grid = args.grid or 61
    objects = _objects(args.objects)
    if base is None:
        try:
            base = make_config(objects=args.objects, grid=args.grid)
        except ConfigError as e:
            raise UsageError(str(e)) from None
    table = load_or_build_table(objects, args.grid, progress=not args.json)
    tb = None if args.table_grid == 0 else bench_table(objects, args.table_grid)
    # Progress goes to stderr with --json (partial results survive a killed run).
    say = lambda r: print(f"  {r['seq']} {r['rollout']} batch {r['batch']}: " + (
        r["error"] if "error" in r else f"{r['train_episodes_per_s']:,.0f} train eps/s {json.dumps(r)}"),
        file=sys.stderr if args.json else sys.stdout, flush=True)
    try:
        report = bench.run_bench(table, args.seq, args.batch, args.rollout, updates=args.updates,
                                 repeats=args.repeats, table_bench=tb, do_profile=not args.no_profile, progress=say,
                                 params=params, base=base,
                                 pretrain_sequences=args.pretrain_sequences or bench.PRETRAIN_SEQUENCES)
    except RunDirError as e:   # a run whose checkpoint does not fit this hapticjax's training state
        raise UsageError(f"--params: {e}") from None
    if args.full_run:
        report["full_runs"] = []
        for seq in args.seq:
            try:
                cfg = make_config(seq=seq, objects=args.objects, grid=args.grid, batch_size=args.full_run_batch,
                                  lr=args.full_run_lr)
            except ConfigError as e:
                raise UsageError(str(e)) from None
            report["full_runs"].append(bench.full_run(table, cfg, seeds=args.full_run_seeds))
            print(f"  full run {seq}: {json.dumps(report['full_runs'][-1])}", file=sys.stderr if args.json else sys.stdout,
                  flush=True)
    report["command"] = " ".join(["hapticjax", *args.argv])
    print(json.dumps(report) if args.json else bench.format_bench(report))
    return 0


def cmd_optimal(args) -> int:
    from hapticjax import optimal  # noqa: PLC0415

    objects = _objects(args.objects)
    if objects.kind != "composite":
        raise UsageError("optimal: needs an object set given as feature tuples (composite or PATH.json)")
    if not 0 < args.b < 1:
        raise UsageError(f"--b must lie in (0, 1), got {args.b}")
    if args.n_max < 1:
        raise UsageError(f"--n-max must be >= 1, got {args.n_max}")
    if args.plot:
        _writable_parent(Path(args.plot), "--plot")
    try:
        summary = optimal.optimal_summary(objects, b=args.b, n_max=args.n_max)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.plot:
        optimal.plot_n_opt_histogram(summary, Path(args.plot))
    print(json.dumps(summary) if args.json else optimal.format_summary(summary))
    return 0


def cmd_baselines(args) -> int:
    from hapticjax import baselines, table  # noqa: PLC0415
    from hapticjax.config import N_MAX_LIMIT  # noqa: PLC0415

    objects = _objects(args.objects)
    args.grid = table.default_grid(objects) if args.grid is None else args.grid
    if not 1 <= args.n_max <= N_MAX_LIMIT:
        raise UsageError(f"--n-max must be in 1..{N_MAX_LIMIT}, got {args.n_max}")
    if not 0 < args.b < 1:
        raise UsageError(f"--b must lie in (0, 1), got {args.b}")
    if args.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
    if not 0 < args.threshold <= 1:
        raise UsageError(f"--threshold must lie in (0, 1], got {args.threshold}")
    if not args.fixed_n or not all(1 <= n <= N_MAX_LIMIT for n in args.fixed_n):
        raise UsageError(f"--fixed-n: every N must be in 1..{N_MAX_LIMIT}, got {','.join(map(str, args.fixed_n))}")
    try:
        given = {"pressure": args.sigma_pressure, "position": args.sigma_position, "rotation": args.sigma_rotation}
        noise = baselines.NoiseModel(**{k: v for k, v in given.items() if v is not None})
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.json:
        _writable_parent(Path(args.json), "--json")
    try:
        tab = table.load_or_build_table(objects, args.grid, progress=not args.quiet)
    except table.TableError as e:
        raise UsageError(str(e)) from None
    # The env's default (EnvConfig.random_shift): the shift is on for mesh sets, off for the others.
    shift = objects.kind == "mesh" if args.random_shift is None else args.random_shift
    summary = baselines.baselines_summary(tab, ns=args.fixed_n, n_max=args.n_max, b=args.b,
                                          episodes=args.episodes, threshold=args.threshold, noise=noise,
                                          seed=args.seed, shift=shift)
    summary.update(objects=objects.name, command=" ".join(["hapticjax", *args.argv]))
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")
    print(baselines.format_baselines(summary))
    return 0


def cmd_objects(args) -> int:
    from hapticjax import optimal  # noqa: PLC0415
    from hapticjax.world.objects import ObjectSetError, composite_json, random_composite_set  # noqa: PLC0415

    try:
        objects = random_composite_set(args.random, args.seed, args.features)
    except ObjectSetError as e:
        raise UsageError(str(e)) from None
    out = Path(args.out)
    _writable_parent(out, "--out")
    if out.is_dir():
        raise UsageError(f"--out {out} is a directory")
    summary = optimal.optimal_summary(objects, b=0.25, n_max=10)
    try:
        out.write_text(json.dumps(composite_json(objects), indent=1) + "\n")
    except OSError as e:
        raise UsageError(f"--out {out}: cannot write ({e.strerror})") from None
    print(json.dumps({"out": str(out), "objects": objects.name, "num_objects": objects.num_objects,
                      "features": [list(f) for f in objects.features],
                      "expected_glances": summary["expected_glances"],
                      "expected_glances_exact": summary["expected_glances_exact"],
                      "fixed_n_accuracy": summary["fixed_n_accuracy"],
                      "expected_reward_b0.25": summary["expected_reward"]}))
    return 0


def cmd_train(args) -> int:
    from hapticjax import run  # noqa: PLC0415
    from hapticjax.config import ConfigError, make_config  # noqa: PLC0415
    from hapticjax.table import TableError  # noqa: PLC0415

    objects = _objects(args.objects)  # an unknown set or a malformed file: exit 2 before anything is written
    if args.grid is None:
        from hapticjax.table import default_grid  # noqa: PLC0415
        args.grid = default_grid(objects)
    flat = {name: getattr(args, name) for name in (
        "seq", "objects", "grid", "b", "n_max", "fixed_n", "epochs", "episodes", "seed", "seeds",
        "pretrain_sequences", "pretrain_max_len", "batch_size", "eval_episodes", "final_eval_episodes", "lr",
        "min_glances", "rollout", "lr_final", "policy_trunk_grad", "entropy_coef", "barrier_coef", "random_shift")
        + GLANCE_EXPLORATION_OPTIONS}
    if args.obs_noise is not None:   # the authors' values on the observed pose (env.py), or none
        flat.update(obs_noise_pos=0.002 if args.obs_noise else 0.0, obs_noise_rot=1.5 if args.obs_noise else 0.0)
    try:
        config = make_config(**flat)
    except ConfigError as e:
        raise UsageError(str(e)) from None
    primary = _join_distributed()
    try:
        result = run.run_training(config, Path(args.out), resume=args.resume, progress=not args.quiet)
    except (run.RunDirError, TableError) as e:
        raise UsageError(str(e)) from None
    except run.NonFiniteLossError as e:
        print(f"hapticjax: error: {e}", file=sys.stderr)
        return 1
    if primary:
        print(run.format_results(result))
    return 0


def cmd_replay(args) -> int:
    from hapticjax import replay  # noqa: PLC0415 - sets MUJOCO_GL before mujoco is imported

    try:
        summary = replay.replay(args.run, args.out, object_index=args.object, seed_index=args.seed_index,
                                which=args.params, sheet=args.all, schematic=args.schematic,
                                progress=not args.quiet)
    except replay.ReplayError as e:
        raise UsageError(str(e)) from None
    print(json.dumps(summary))
    return 0


def _join_distributed() -> bool:
    """Join the multi-process run the environment describes (HAPTICJAX_COORDINATOR, HAPTICJAX_NUM_PROCESSES,
    HAPTICJAX_PROCESS_ID, or jax's cluster detection; parallel.initialize_distributed) before any jax
    backend starts; returns whether this process is the one that prints and writes (process 0)."""
    from hapticjax import parallel  # noqa: PLC0415

    try:
        parallel.initialize_distributed()
    except parallel.DistributedConfigError as e:
        raise UsageError(str(e)) from None
    return parallel.is_primary()


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="hapticjax", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="verb", required=True, parser_class=_Parser)

    b = sub.add_parser("build-table", help="build (or load) the cached glance table")
    b.add_argument("--objects", default="composite", help="composite, ham or PATH.json")
    b.add_argument("--grid", type=_grid, default=None,
                   help="grid cells per glance parameter (default 61; 31 for a mesh set), or GX,GY[,GPHI] "
                        "(a mesh set's yaw phi)")
    b.add_argument("--export", help="also write the arrays to FILE.npz")
    b.add_argument("--cache", help="cache directory (default $HAPTICJAX_CACHE or ~/.cache/hapticjax)")
    b.add_argument("--rebuild", action="store_true", help="rebuild even if a valid cached table exists")
    b.add_argument("--backend", choices=("mjx", "c"), default=None,
                   help="the engine that builds it: mjx, or c (C MuJoCo, mesh sets only); default "
                        "$HAPTICJAX_TABLE_BACKEND, else c for a mesh set (on a GPU machine too: faster on its "
                        "cores than MJX on the GPU) and mjx otherwise, and then a cached table of either "
                        "engine is used (docs/ycb.md 'The CPU build', 'The GPU target')")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=cmd_build_table)

    r = sub.add_parser("render", help="render every object and the tactile atlas as PNGs")
    r.add_argument("--objects", default="composite")
    r.add_argument("--out", required=True, help="output directory")
    r.add_argument("--grid", type=_grid, default=None,
                   help="mesh sets: the atlas's grid (cells per axis, from the glance table; default 5)")
    r.add_argument("--quiet", action="store_true", help="no progress bar if the mesh table must be built")
    r.set_defaults(func=cmd_render)

    bt = sub.add_parser("bench-table", help="time the full table build (compile included)")
    bt.add_argument("--objects", default="composite")
    bt.add_argument("--grid", type=_grid, default=61, help="table grid (default 61)")
    bt.add_argument("--chunk", type=int, default=None, help="glances per compiled call")
    bt.add_argument("--mesh-pool", action="store_true",
                    help="a mesh set as one program over a pool of every object's pieces (default: one per object)")
    bt.add_argument("--json", action="store_true", help="one-line JSON")
    bt.set_defaults(func=cmd_bench_table)

    be = sub.add_parser("bench", help="training and rollout episodes/s, compile apart; table rollouts/s")
    be.add_argument("--objects", default=None, help="composite (default), ham or PATH.json")
    be.add_argument("--grid", type=_grid, default=None, help="table of the training benchmark (default 61)")
    be.add_argument("--seq", type=_csv(str), default=None, help="comma list (default both)")
    be.add_argument("--params", default="untrained",
                    help="parameters the timed updates start from: untrained (default: the fresh initialisation), "
                         "pretrained (after a short classifier pre-training) or RUN_DIR (seed 0's final parameters "
                         "of a trained run; its seq, objects and grid are then the bench's)")
    be.add_argument("--pretrain-sequences", type=int, default=None,
                    help="pre-training sequences per object of --params pretrained (default 1000)")
    be.add_argument("--batch", type=_csv(int), default=(256, 1024, 4096),
                    help="episodes (or stream slots) per update, comma list (default 256,1024,4096)")
    be.add_argument("--rollout", type=_csv(str), default=("episodes", "stream"), help="comma list (default both)")
    be.add_argument("--updates", type=int, default=4, help="sequential updates per timed call (default 4)")
    be.add_argument("--repeats", type=int, default=5, help="timed calls after one warm-up (default 5)")
    be.add_argument("--table-grid", type=_table_grid, default=13,
                    help="grid of the table-build benchmark, 0 to skip (default 13)")
    be.add_argument("--no-profile", action="store_true", help="skip the per-stage breakdown")
    be.add_argument("--full-run", action="store_true",
                    help="also time a whole default run (paper budget) per --seq, compile apart")
    be.add_argument("--full-run-batch", type=int, default=None, help="episodes per update of the full run")
    be.add_argument("--full-run-lr", type=float, default=None, help="learning rate of the full run")
    be.add_argument("--full-run-seeds", type=int, default=1, help="seeds vmapped in the full run")
    be.add_argument("--json", action="store_true", help="one JSON object")
    be.set_defaults(func=cmd_bench)

    o = sub.add_parser("optimal", help="the analytic optimum (DP over knowledge states)")
    o.add_argument("--objects", default="composite")
    o.add_argument("--b", type=float, default=0.25)
    o.add_argument("--n-max", type=int, default=10)
    o.add_argument("--json", action="store_true")
    o.add_argument("--plot", help="write the N_opt histogram (Fig. 5) to this PNG")
    o.set_defaults(func=cmd_optimal)

    bl = sub.add_parser("baselines", help="random fixed-N glances and the Bayes-greedy oracle, from the table")
    bl.add_argument("--objects", default="composite", help="composite, ham, ycb, ycb:ID,... or PATH.json")
    bl.add_argument("--grid", type=_grid, default=None, help="table grid (default 61; 31 for a mesh set)")
    bl.add_argument("--n-max", type=int, default=10, help="the oracle's most glances (default 10)")
    bl.add_argument("--b", type=float, default=0.25, help="balancing factor of the oracle's reward (default 0.25)")
    bl.add_argument("--episodes", type=int, default=200, help="noisy episodes per object (default 200)")
    bl.add_argument("--fixed-n", type=_csv(int), default=(1, 2, 3, 4, 5, 6),
                    help="the random baseline's glance counts, comma list (default 1,2,3,4,5,6)")
    bl.add_argument("--threshold", type=float, default=0.99,
                    help="the oracle stops once the posterior's maximum reaches this (default 0.99)")
    bl.add_argument("--sigma-pressure", type=float, default=None, help="noise std per taxel (default 0.05)")
    bl.add_argument("--sigma-position", type=float, default=None,
                    help="noise std of the pad position, m (default 0.002)")
    bl.add_argument("--sigma-rotation", type=float, default=None,
                    help="noise std per quaternion component (default sin(1.5 deg / 2) = 0.0131)")
    bl.add_argument("--random-shift", action=argparse.BooleanOptionalAction, default=None,
                    help="model the env's random cell shift of the object (default: on for a mesh set, as the env)")
    bl.add_argument("--seed", type=int, default=0)
    bl.add_argument("--json", help="also write the full summary (per-object numbers included) to FILE.json")
    bl.add_argument("--quiet", action="store_true", help="no progress bar if the table is built")
    bl.set_defaults(func=cmd_baselines)

    ob = sub.add_parser("objects", help="write a random composite object set (JSON) and print its optimum")
    ob.add_argument("--random", type=int, required=True, metavar="K", help="number of distinct objects (2..1296)")
    ob.add_argument("--seed", type=int, default=0, help="the set is a pure function of K and the seed")
    ob.add_argument("--features", type=_csv(int), default=None,
                    help="comma list of the features to draw from (default all 6: 0..5)")
    ob.add_argument("--out", required=True, help="FILE.json (usable as --objects FILE.json)")
    ob.set_defaults(func=cmd_objects)

    t = sub.add_parser("train", help="pre-train, train with REINFORCE and evaluate")
    t.add_argument("--seq", default="lstm", help="lstm or transformer")
    t.add_argument("--objects", default="composite")
    t.add_argument("--grid", type=_grid, default=None,
                   help="table grid: G per glance parameter, or GX,GY[,GPHI] (a mesh set's yaw; default 61, "
                        "31 for a mesh set: 31 x 31 x 9)")
    t.add_argument("--b", type=float, default=None, help="balancing factor in (0, 1) (default 0.25)")
    t.add_argument("--n-max", type=int, default=None, help="most glances (default 10)")
    t.add_argument("--epochs", type=int, default=None, help="default 200")
    t.add_argument("--episodes", type=int, default=None, help="per epoch (default 1000)")
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--seeds", type=int, default=None, help="train this many seeds at once (vmapped)")
    t.add_argument("--fixed-n", type=int, default=None, help="fixed number of glances (default: dynamic)")
    t.add_argument("--pretrain-sequences", type=int, default=None, help="per object (default 10000)")
    t.add_argument("--pretrain-max-len", type=int, default=None,
                   help="longest pre-training sequence (default 8, the paper's)")
    t.add_argument("--batch-size", type=int, default=None, help="episodes per gradient update")
    t.add_argument("--eval-episodes", type=int, default=None,
                   help="stochastic evaluation episodes per object after each epoch (default 10)")
    t.add_argument("--final-eval-episodes", type=int, default=None,
                   help="the same for the final evaluation (default 100)")
    t.add_argument("--lr", type=float, default=None, help="learning rate")
    t.add_argument("--min-glances", type=int, default=None, help="glances before STOP is allowed (default 1)")
    t.add_argument("--lr-final", type=float, default=None,
                   help="final fraction of the learning rates (cosine decay; default 0.1, 1 = constant)")
    t.add_argument("--rollout", default=None, help="episodes (default) or stream (auto-reset slots)")
    t.add_argument("--policy-trunk-grad", action="store_const", const=True, default=None,
                   help="let the REINFORCE gradient reach the embedding and sequence model (default: heads only)")
    t.add_argument("--entropy-coef", type=float, default=None, help="decision entropy bonus (default 0.01)")
    t.add_argument("--barrier-coef", type=float, default=None,
                   help="decision log-barrier bonus, keeps STOP explored (default 0.01; policy.decision_log_barrier)")
    t.add_argument("--obs-noise", action=argparse.BooleanOptionalAction, default=None,
                   help="noise on the observed pad pose, N(0, 2 mm) per axis and N(0, 1.5 deg) about a random axis "
                        "(the authors'; default on for mesh sets, off for composite and ham)")
    t.add_argument("--random-shift", action=argparse.BooleanOptionalAction, default=None,
                   help="a random whole-cell shift of the object per episode that keeps its footprint on the grid "
                        "(the authors'; default on for mesh sets, off for composite and ham)")
    add_glance_exploration_args(t)
    t.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=cmd_train)

    rp = sub.add_parser("replay", help="picture (PNG, or GIF per glance) of the trained policy's episode on an object")
    rp.add_argument("--run", required=True, help="run directory (hapticjax train --out)")
    which = rp.add_mutually_exclusive_group()
    which.add_argument("--object", type=int, default=0, help="object index (default 0)")
    which.add_argument("--all", action="store_true", help="a contact sheet of every object, one row each")
    rp.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds (default 0)")
    rp.add_argument("--params", default="best", choices=("best", "last"),
                    help="the best epoch's parameters (eval.json's headline, default) or the last epoch's")
    rp.add_argument("--schematic", action="store_true",
                    help="draw the top view from the object geometry instead of a MuJoCo render")
    rp.add_argument("--out", required=True, help="FILE.png (.pdf, .svg), or FILE.gif: one frame per glance")
    rp.add_argument("--quiet", action="store_true")
    rp.set_defaults(func=cmd_replay)
    return p


def use_all_cpu_cores() -> None:
    """One XLA host device per core, so sharded work (the glance-table build) uses every core of a
    CPU machine; set before jax is imported, and never over a user's own setting."""
    import os  # noqa: PLC0415

    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags and "jax" not in sys.modules:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def main(argv=None) -> int:
    use_all_cpu_cores()
    from hapticjax import compile_cache  # noqa: PLC0415 - imports jax, so after use_all_cpu_cores
    compile_cache.enable()               # off with HAPTICJAX_NO_COMPILE_CACHE=1
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        args.argv = list(sys.argv[1:] if argv is None else argv)
        return args.func(args)
    except UsageError as e:
        print(f"hapticjax: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("hapticjax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
