"""``tactile-bb``: the command line. It parses arguments and calls the library.

Every error is one line on stderr: exit status 2 for a bad argument or input file
(named in the message), 1 for a failure while working. Output folders are checked
writable before any work starts, so a long computation never ends in a lost result.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

MAX_SEED = 2**32 - 1  # PRNG keys and NumPy generators both take any seed up to here


def _seed(text: str) -> int:
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 0 <= seed <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"must lie in [0, {MAX_SEED}], got {seed}")
    return seed


def _seeds(text: str) -> list[int]:
    return [_seed(s.strip()) for s in text.split(",") if s.strip()]


def _arena(spec: str):
    from tactile_bb.sim.arena import load_arena, paper_arena

    return paper_arena() if spec == "paper" else load_arena(spec)


def _table_sizes(spec: str):
    """``--sizes``: 'arena' (the model is told the arena's size) or 'WxB[xL],...' (dm)."""
    if spec == "arena":
        return None
    try:
        sizes = tuple(tuple(float(v) for v in item.lower().split("x")) for item in spec.split(","))
    except ValueError:
        sizes = ()
    if not sizes or any(len(z) not in (2, 3) for z in sizes):
        raise ValueError(f"--sizes: expected 'arena' or sizes like '6x4,8x5,4x4x0.3' (dm: width x breadth "
                         f"[x leg width]), got {spec!r}")
    return sizes


def _count(value: str) -> int:
    try:
        count = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {value!r}") from None
    if count < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {value!r}")
    return count


def _noise(spec: str):
    if "," in spec:
        try:
            sigma_r, sigma_theta = (float(v) for v in spec.split(","))
        except ValueError:
            raise SystemExit(f"--noise: expected a preset name or 'sigma_r,sigma_theta', got {spec!r}") from None
        return (sigma_r, sigma_theta)
    return spec


def cmd_map(args) -> int:
    from tactile_bb.compilation import Beside, spare_cores
    from tactile_bb.exported import preload_seconds, preloads
    from tactile_bb.files import check_output_folder, write_json
    from tactile_bb.inference.blackboard import TABLE_REACH
    from tactile_bb.mapping import MappingSettings, run_mapping
    from tactile_bb.mapping.fused import FusedSettings, checkpoint_name, run_fused_mapping
    from tactile_bb.plotting import montage
    from tactile_bb.sim.contacts import noise_preset

    if args.resume and args.mode == "paper":
        raise ValueError("--resume continues a fused map's rounds: it needs --mode fused")
    share = _join_job(args)  # before anything starts JAX
    arena, noise = _arena(args.arena), noise_preset(_noise(args.noise))  # fail before any work
    sizes = _table_sizes(args.sizes)
    if sizes is not None:
        FusedSettings(table_sizes=sizes)  # a bad size is named now, not after the per-pose map
    out = check_output_folder(args.out)
    if share.count > 1 and args.mode == "paper":
        raise ValueError("a map split over processes splits the fused map's ladders: it needs --mode fused")
    settings = MappingSettings.fast() if args.fast else MappingSettings(acceptance=args.acceptance)
    num_poses = settings.grid[0] * settings.grid[1] * settings.grid[2]
    sensor = None
    if args.sensor == "physics":
        from tactile_bb.physical_sensor import PhysicalSensorSettings, calibrate

        print("calibrating the physical sensor (whisker physics, radial and wall datasets) ...", flush=True)
        sensor = calibrate(args.seed, PhysicalSensorSettings.fast() if args.fast else PhysicalSensorSettings())
        print(f"radial se {sensor.radial_se_mm:.2f} mm, orientation se {sensor.orientation_se_deg:.1f} deg: "
              f"sigma_r {sensor.sigma_r:.3f} dm, sigma_theta {sensor.sigma_theta:.3f} rad", flush=True)
    # The device's defaults: wider ladders on an accelerator, where chains run side by side.
    fused_settings = FusedSettings.fast(table_sizes=sizes) if args.fast else FusedSettings.for_device(table_sizes=sizes)
    fused = None
    checkpoint = out / "checkpoint"
    if args.resume and (checkpoint / f"{checkpoint_name(share)}.json").exists():
        print(f"resuming the fused map from {checkpoint}", flush=True)
    if share.count > 1:
        # Every process runs its ladders at once (they meet between rounds); then the
        # first adds the per-pose map and writes the files.
        print(f"process {share.index} of {share.count}: fused map of {num_poses} poses, "
              f"{fused_settings.num_chains // share.count} of its {fused_settings.num_chains} ladders", flush=True)
        fused = run_fused_mapping(arena, noise, args.seed, fused_settings, progress=share.index == 0, sensor=sensor,
                                  checkpoint=checkpoint, resume=args.resume)
        if share.index > 0:
            return 0
    label = f"{noise.name} noise" if sensor is None else "physical sensor"
    print(f"mapping {num_poses} poses ({label}, seed {args.seed}, {args.mode} mode); the first run compiles ...", flush=True)

    def fused_map():
        return run_fused_mapping(arena, noise, args.seed, fused_settings, progress=True, sensor=sensor,
                                 checkpoint=checkpoint, resume=args.resume)

    if args.mode != "paper" and fused is None and not preloads():
        # The two maps are independent: where their programs are to be compiled, the
        # fused one runs beside the per-pose one, so that both compile at once (XLA's
        # compiles leave the other cores idle). Each map's numbers are those it gives
        # alone. A run like the last one loads its programs in the background instead,
        # and keeps the maps one after the other.
        fused_map = Beside(fused_map).wait
        # Two maps compiling at once keep two cores busy: the per-pose polish compiles
        # beside them only on a host of four cores or more (on two, a first run gained
        # nothing: 55.2 and 62.3 s against 48.3 and 60.9 s).
        compile_beside = spare_cores(4)
    else:
        compile_beside = None  # as the host allows
    result = run_mapping(arena, noise, args.seed, settings, progress=True, sensor=sensor,
                         compile_beside=compile_beside)
    m = result.metrics
    print(f"per pose: precision {m['precision']:.3f}  recall {m['recall']:.3f}  f1 {m['f1']:.3f}  "
          f"tables found {m['tables_found']}/{len(result.arena.tables)}  phantoms {m['phantoms']} "
          f"({m['phantoms_near_walls']} near walls)  {m['runtime_s']:.1f} s")
    if m["capacity_overflow"]:
        print(f"note: {m['capacity_overflow']} proposals found a pose's board full ({settings.max_tables} tables, "
              f"{settings.max_legs} legs) or moved a table reaching more than {TABLE_REACH} legs, and were rejected "
              "(MappingSettings sets the capacities)")
    if args.mode == "paper":
        write_json(out / "map.json", {"per_pose": result.map_tables()})
        write_json(out / "metrics.json", {**result.metrics, "background_load_s": preload_seconds()})
        montage(result, out / "map.png")
        print(f"wrote {out / 'map.json'}, {out / 'metrics.json'}, {out / 'map.png'}")
        return 0
    from tactile_bb.plotting import fused_map_figure

    if fused is None:
        fused = fused_map()
    f = fused.metrics
    write_json(out / "map.json", {**fused.to_json(), "per_pose": result.map_tables()})
    # Programs loaded while other work ran: not in stage_compile_s, which counts the waits.
    write_json(out / "metrics.json", {**f, "per_pose": result.metrics, "background_load_s": preload_seconds()})
    fused_map_figure(fused, out / "map.png")
    montage(result, out / "per_pose.png")

    def show(value):
        return "n/a" if value is None or value != value else f"{value:.3f}"

    print(f"fused map: precision {show(f['precision'])}  recall {show(f['recall'])}  f1 {show(f['f1'])}  "
          f"tables {f['map_tables']} (found {f['tables_found']}/{f['tables']})  phantoms {f['phantoms']} "
          f"({f['phantoms_near_walls']} near walls)  centre error {show(f['centre_error'])} dm  "
          f"R-hat {show(f['rhat_num_tables'])} after {f['rounds']} round(s) ({f['stopped'] or 'running'})  "
          f"{f['runtime_s']:.1f} s")
    if f["capacity_overflow"]:
        print(f"note: {f['capacity_overflow']} proposals found a board full ({fused_settings.max_tables} tables, "
              f"{fused_settings.max_legs} legs, {fused_settings.max_walls} wall pieces) or moved a table reaching more "
              f"than {TABLE_REACH} legs, and were rejected; {f['capacity_overflow_beta1']} of them came from the chains "
              "at beta = 1, whose boards are the map (the hotter rungs' boards fill first). The map is the posterior "
              "over boards of at most that many objects (FusedSettings sets the capacities)")
    print(f"wrote {out / 'map.json'}, {out / 'metrics.json'}, {out / 'map.png'}, {out / 'per_pose.png'}")
    return 0


def _join_job(args):
    """This process's share of a multi-process job (``tactile_bb.distributed``)."""
    from tactile_bb.distributed import start

    return start(args.coordinator, args.num_processes, args.process_id, detect=args.distributed)


def cmd_sweep(args) -> int:
    from tactile_bb.files import check_output_folder
    from tactile_bb.mapping import MappingSettings
    from tactile_bb.plotting import plot_sweep
    from tactile_bb.sim.contacts import noise_preset
    from tactile_bb.sweep import run_sweep

    noises = [n.strip() for n in args.noise.split(",") if n.strip()]
    for n in noises:
        noise_preset(n)  # fail early on an unknown preset
    seeds = args.seeds
    if not noises or not seeds:
        raise ValueError("sweep: --noise and --seeds must each name at least one value")
    check_output_folder(args.out)
    share = _join_job(args)
    settings = MappingSettings.fast() if args.fast else MappingSettings()
    if args.arena == "random":
        from tactile_bb.sim.arena import random_arena

        arena = lambda seed: random_arena(seed, args.tables)  # noqa: E731 - one random arena per seed
    else:
        arena = _arena(args.arena)
    rows = run_sweep(arena, noises, seeds, args.out, settings, share=share)
    if share.index == 0:
        plot_sweep(rows, Path(args.out) / "sweep.png")
        print(f"wrote {Path(args.out) / 'sweep.csv'} and sweep.png ({len(rows)} runs)")
    return 0


def cmd_ablation(args) -> int:
    from tactile_bb.ablation import MODES, run_ablation
    from tactile_bb.files import check_output_folder
    from tactile_bb.plotting import plot_ablation
    from tactile_bb.sim.contacts import noise_preset

    noises = [n.strip() for n in args.noise.split(",") if n.strip()]
    for n in noises:
        noise_preset(n)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()] if args.modes else list(MODES)
    if args.arenas < 0:
        raise ValueError(f"--arenas must be >= 0, got {args.arenas}")
    out = check_output_folder(args.out)
    sizes = None if args.sizes is None else _table_sizes(args.sizes)
    classes = None if args.classes is None else _table_sizes(args.classes)
    share = _join_job(args)
    rows = run_ablation(args.arenas, out, noises, modes, sizes=sizes, num_chairs=args.chairs, num_posts=args.posts,
                        classes=classes, share=share)
    if share.index != 0:
        return 0
    plot_ablation(rows, out / "ablation.png")
    for r in rows:
        f1 = r["f1"]["mean"]
        print(f"{r['mode']:14s} {r['noise']:10s} f1 {'n/a' if f1 is None else f'{f1:.3f}'} "
              f"phantoms {r['phantoms']['mean']:.1f}")
    print(f"wrote {out / 'ablation.json'} and ablation.png")
    return 0


def cmd_explore(args) -> int:
    from tactile_bb.exploration.experiment import run_exploration_experiment
    from tactile_bb.exploration.loop import POLICIES, ExploreSettings
    from tactile_bb.files import check_output_folder
    from tactile_bb.plotting import plot_exploration
    from tactile_bb.sim.contacts import noise_preset

    share = _join_job(args)  # before anything starts JAX
    noise = _noise(args.noise)
    noise_preset(noise)
    policies = [p.strip() for p in args.policies.split(",") if p.strip()] if args.policies else list(POLICIES)
    if args.arenas < 1:
        raise ValueError(f"--arenas must be >= 1, got {args.arenas}")
    settings = ExploreSettings.fast() if args.fast else ExploreSettings()
    if args.poses is not None:
        settings = ExploreSettings(**{**{f: getattr(settings, f) for f in settings.__dataclass_fields__},
                                      "num_poses": args.poses})
    out = check_output_folder(args.out)
    summary = run_exploration_experiment(args.arenas, out, policies, noise, settings, share=share)
    if share.index != 0:
        return 0
    plot_exploration(summary, out / "explore.png")
    for policy, entry in summary["policies"].items():
        reach = summary.get("poses_to_random_final_f1", {}).get(policy)
        print(f"{policy:10s} final F1 {entry['final_f1_mean']:.3f} +- {entry['final_f1_std']:.3f}, "
              f"poses to random's final F1: {'never' if reach is None else reach}, "
              f"decision {entry['median_update_s'] + entry['median_score_s']:.2f} s")
    print(f"wrote {out / 'explore.json'} and explore.png")
    return 0


def cmd_arena(args) -> int:
    from tactile_bb.sim.arena import paper_arena, random_arena, save_arena

    from tactile_bb.files import check_output_folder

    if args.paper == args.random:
        raise ValueError("arena: give exactly one of --paper or --random")
    check_output_folder(Path(args.out).parent, "--out's folder")
    sizes = None if args.sizes is None else _table_sizes(args.sizes)
    if args.paper and (sizes is not None or args.chairs or args.posts):
        raise ValueError("arena: --sizes, --chairs and --posts make a --random arena")
    arena = paper_arena() if args.paper else random_arena(args.seed, args.tables, sizes=sizes, num_chairs=args.chairs,
                                                          num_posts=args.posts)
    save_arena(arena, args.out)
    print(f"wrote {args.out} ({len(arena.tables)} tables, {len(arena.chairs)} chairs, {len(arena.posts)} posts)")
    return 0


def cmd_physics_dataset(args) -> int:
    from tactile_bb.files import check_output_folder
    from tactile_bb.sim.datasets import orientation_dataset, radial_dataset, save_dataset

    check_output_folder(args.out)
    make = radial_dataset if args.kind == "radial" else orientation_dataset
    print(f"simulating the {args.kind} dataset ({args.backend} backend, seed {args.seed}) ...", flush=True)
    data = make(seed=args.seed, repeats=args.repeats, backend=args.backend) if args.repeats else \
        make(seed=args.seed, backend=args.backend)
    npz, meta = save_dataset(data, args.out, args.kind)
    print(f"wrote {npz} ({data['counts'].shape[0]} runs) and {meta}")
    return 0


def cmd_sensing_report(args) -> int:
    from tactile_bb.files import check_output_folder, write_json
    from tactile_bb.sensing.report import format_report, sensing_report
    from tactile_bb.sim.datasets import load_dataset, orientation_dataset, radial_dataset, save_dataset

    if args.data is not None and not Path(args.data).is_dir():
        raise ValueError(f"--data: no such folder {args.data}")
    out = check_output_folder(args.out)
    data = {}
    for kind, make in (("radial", radial_dataset), ("orientation", orientation_dataset)):
        path = Path(args.data) / f"{kind}.npz" if args.data else None
        if path is not None and path.exists():
            data[kind] = load_dataset(path)
        else:
            print(f"simulating the {kind} dataset (C backend, seed {args.seed}) ...", flush=True)
            data[kind] = make(seed=args.seed)
            save_dataset(data[kind], out, kind)
    report = sensing_report(data["radial"], data["orientation"], seed=args.seed)
    write_json(out / "sensing.json", report)
    print(format_report(report))
    print(f"wrote {out / 'sensing.json'}")
    return 0


def _job_arguments(p) -> None:
    job = p.add_argument_group("multi-process job (jax.distributed; the processes share --out)")
    job.add_argument("--coordinator", help="HOST:PORT of process 0 (else $JAX_COORDINATOR_ADDRESS)")
    job.add_argument("--num-processes", type=int, help="processes in the job (else $JAX_NUM_PROCESSES)")
    job.add_argument("--process-id", type=int, help="this process's index, from 0 (else $JAX_PROCESS_ID)")
    job.add_argument("--distributed", action="store_true",
                     help="read what is not given from the cluster (SLURM, Open MPI, Kubernetes)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tactile-bb", description="Bayesian blackboard mapping from whisker touch",
        epilog="Compiled programs are cached in ~/.cache/tactile_bb/jax (or $XDG_CACHE_HOME), so only a first run "
               "compiles: TACTILE_BB_CACHE_DIR=<folder> moves the cache, TACTILE_BB_CACHE_DIR=off turns it off.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("map", help="map an arena from 400 poses: the fused map and the paper's per-pose experiment")
    p.add_argument("--arena", default="paper", help="'paper' or an arena JSON file")
    p.add_argument("--noise", default="realistic", help="noiseless | realistic | noisy | 'sigma_r,sigma_theta'")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--mode", choices=("fused", "paper"), default="fused",
                   help="fused: one map of the arena (walls, free space) beside the paper's per-pose guesses; "
                        "paper: the per-pose experiment alone")
    p.add_argument("--acceptance", choices=("rjmcmc", "paper"), default="rjmcmc")
    p.add_argument("--sensor", choices=("geometric", "physics"), default="geometric",
                   help="reports from the geometric contact model with --noise, or from simulated whisker strain "
                        "through the calibrated classifiers (--noise ignored)")
    p.add_argument("--sizes", default="6x4,8x5",
                   help="the rival table sizes the fused map weighs (dm), or 'arena' to tell it the arena's")
    p.add_argument("--fast", action="store_true", help="fewer chains and steps")
    p.add_argument("--resume", action="store_true",
                   help="continue the fused map from OUT/checkpoint (saved after every round), bit for bit; "
                        "without it a run starts afresh and replaces the checkpoint")
    p.add_argument("--out", required=True)
    _job_arguments(p)
    p.set_defaults(fn=cmd_map)

    p = sub.add_parser("sweep", help="resumable sweep over noise levels and seeds")
    p.add_argument("--arena", default="paper", help="'paper', an arena JSON file, or 'random' (one per seed)")
    p.add_argument("--tables", type=int, default=6, help="tables per random arena")
    p.add_argument("--noise", default="noiseless,realistic,noisy")
    p.add_argument("--seeds", type=_seeds, default="0,1,2")
    p.add_argument("--fast", action="store_true")
    p.add_argument("--out", required=True)
    _job_arguments(p)
    p.set_defaults(fn=cmd_sweep)

    p = sub.add_parser("ablation", help="paper vs fused map without walls, free space or the soft side rule (resumable)")
    p.add_argument("--arenas", type=int, default=20, help="random six-table arenas beside the paper's")
    p.add_argument("--noise", default="noiseless,realistic,noisy")
    p.add_argument("--modes", default="", help="comma-separated subset of paper,no_walls,no_free_space,nearest_side,all,told_sizes")
    p.add_argument("--sizes", default=None, help="table sizes the random arenas mix, e.g. '6x4,8x5x0.6' (dm; a third number is the leg width)")
    p.add_argument("--chairs", type=_count, default=0, help="chairs in each random arena")
    p.add_argument("--posts", type=_count, default=0, help="lone legs in each random arena")
    p.add_argument("--classes", default=None,
                   help="the rival sizes the fused modes weigh (as map's --sizes; default: map's default)")
    p.add_argument("--out", required=True)
    _job_arguments(p)
    p.set_defaults(fn=cmd_ablation)

    p = sub.add_parser("explore", help="closed-loop exploration: random, coverage, the paper's entropy and ours, "
                                       "on random arenas (resumable)")
    p.add_argument("--arenas", type=int, default=20, help="random six-table arenas")
    p.add_argument("--poses", type=int, default=None, help="whisks per run (default 200)")
    p.add_argument("--policies", default="", help="comma-separated subset of random,coverage,paper,corrected")
    p.add_argument("--noise", default="realistic", help="noiseless | realistic | noisy | 'sigma_r,sigma_theta'")
    p.add_argument("--fast", action="store_true", help="fewer chains and steps, 12 poses")
    p.add_argument("--out", required=True)
    _job_arguments(p)
    p.set_defaults(fn=cmd_explore)

    p = sub.add_parser("physics-dataset", help="simulate whisker strain datasets (MuJoCo)")
    p.add_argument("--kind", choices=("radial", "orientation"), required=True)
    p.add_argument("--backend", choices=("c", "mjx", "auto"), default="c",
                   help="whisker physics: the C engine, MJX (Warp on a GPU with warp-lang, else JAX), or auto "
                        "(MJX on a GPU, C otherwise)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--repeats", type=int, default=0, help="runs per point or angle (default: the paper's)")
    p.add_argument("--out", required=True)
    p.set_defaults(fn=cmd_physics_dataset)

    p = sub.add_parser("sensing-report", help="cross-validate the paper's classifiers and ours")
    p.add_argument("--data", help="folder with radial.npz and orientation.npz (simulated if absent)")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--out", required=True)
    p.set_defaults(fn=cmd_sensing_report)

    p = sub.add_parser("arena", help="write the built-in or a random arena as JSON")
    p.add_argument("--paper", action="store_true")
    p.add_argument("--random", action="store_true")
    p.add_argument("--tables", type=int, default=6)
    p.add_argument("--sizes", default=None, help="table sizes to mix, e.g. '6x4,8x5x0.6' (dm; one drawn per table; a third number is its leg width)")
    p.add_argument("--chairs", type=_count, default=0, help="chairs (4 x 4 dm frames, 0.3 dm legs)")
    p.add_argument("--posts", type=_count, default=0, help="lone legs")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--out", required=True)
    p.set_defaults(fn=cmd_arena)
    return parser


def _session_key(args) -> str:
    """What decides the programs a command runs: its arguments but where it writes and
    the seed (a map of another seed runs the same programs, or nearly)."""
    return repr(sorted((k, repr(v)) for k, v in vars(args).items() if k not in ("fn", "out", "resume", "seed")))


def main(argv=None) -> int:
    from tactile_bb.compilation import use_compilation_cache, use_quick_compilation
    from tactile_bb.exported import preloading
    from tactile_bb.parallel import use_cpu_cores

    args = build_parser().parse_args(argv)
    use_quick_compilation()  # before JAX starts: it reads XLA_FLAGS once
    use_cpu_cores(warn=False)  # batches spread over every CPU core (no effect on a GPU or once JAX started)
    use_compilation_cache()  # later runs load what a first run compiled
    try:
        with preloading(_session_key(args)):  # a run like the last loads its programs in the background
            return args.fn(args)
    except ValueError as e:  # a bad argument or input, named in the message
        from tactile_bb.checkpoint import CheckpointError

        print(f"tactile-bb: error: {e}", file=sys.stderr)
        return 1 if isinstance(e, CheckpointError) else 2  # a checkpoint that cannot be resumed: a failure
    except OSError as e:
        where = f" ({e.filename})" if e.filename else ""
        print(f"tactile-bb: error: {e.strerror or e}{where}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("tactile-bb: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - one line for the user; the traceback on request
        if os.environ.get("TACTILE_BB_DEBUG"):
            raise
        print(f"tactile-bb: error: {type(e).__name__}: {e} (set TACTILE_BB_DEBUG=1 for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
