"""``bordertwin detector``: train the camera CNN detector, and evaluate it against the classical one.

    bordertwin detector train --out twin/weights/detector_cnn.pt --force
    bordertwin detector eval --frames 3000 --seed 2026 --plot docs/detector_recall_vs_altitude.png --force
    bordertwin detector calibrate --frames-per-bin 150 --seed 31337

Training frames are rendered fresh each step by the scenario's camera with exact
labels; ``--heldout`` frames from a different seed are scored at the end. ``eval``
renders its own held-out set and prints precision, recall and false alarms per
100 frames for both detectors, overall and binned by altitude, visibility and
land cover, and recall by kind of intruder (``--own-weather``: every frame in the
scenario's visibility and rain). ``calibrate`` fits the analytic sensor (``sensor.kind = "analytic"``)
to the CNN's per-frame recall and false alarms and prints a ``[sensor]`` table.
Everything uses one CPU thread.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bordertwin.cli import seed_arg
from bordertwin.outputs import output_file, to_json

HELDOUT_SEED_OFFSET = 1_000_003
CALIBRATION_SEED_OFFSET = 2_000_003
CALIBRATION_FRAMES = 400  # fresh frames the score's logit offset is fitted on after training
AP_FLOOR = 0.02  # detections down to this score feed the average precision


def register(sub) -> None:
    p = sub.add_parser("detector", help="train or evaluate the camera intrusion detector",
                       description="Train the CNN intrusion detector on the twin's frames, or evaluate it.")
    dsub = p.add_subparsers(dest="detector_command", metavar="ACTION", required=True)
    t = dsub.add_parser("train", help="train the CNN on freshly rendered, exactly labelled frames",
                        description="Train the CNN detector. The defaults are the shipped weights' recipe "
                        "(twin.detector_training.TrainConfig).")
    _train_arguments(t)
    t.add_argument("--heldout", type=int, default=1000, help="held-out frames scored after training")
    t.add_argument("--out", default="twin/weights/detector_cnn.pt", help="weights file to write")
    t.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    t.set_defaults(func=run_train)
    e = dsub.add_parser("eval", help="precision/recall of both detectors on a fresh held-out set")
    e.add_argument("--scenario", default="normal")
    e.add_argument("--frames", type=int, default=3000, help="held-out frames (default: 3000)")
    e.add_argument("--seed", type=seed_arg, default=2026, help="seed of the held-out set")
    e.add_argument("--weights", default="", help="CNN weights (default: the shipped ones)")
    e.add_argument("--threshold", type=float, default=None, help="score threshold (default: sensor.threshold)")
    e.add_argument("--maps", type=int, default=0,
                   help="render the frames over this many generated maps (seed --map-seed) instead of the scenario's")
    e.add_argument("--map-seed", type=seed_arg, default=None,
                   help="generator seed of those maps (default: twin.detector_training.HELDOUT_MAP_SEED, "
                        "never trained on)")
    e.add_argument("--own-weather", action="store_true",
                   help="render every frame in the scenario's own visibility and rain (e.g. storm's 800 m fog and "
                        "8 mm/h) instead of the mixed clear, haze and fog set")
    e.add_argument("--plot", default="", help="write a PNG of recall vs altitude here")
    e.add_argument("--pr-plot", default="", help="write a PNG of both detectors' precision-recall curves here")
    e.add_argument("--json", action="store_true", help="print the results as JSON")
    e.add_argument("--force", action="store_true", help="overwrite an existing --plot or --pr-plot file")
    e.set_defaults(func=run_eval)
    c = dsub.add_parser("calibrate", help="fit the analytic sensor's parameters to the CNN's measured curves")
    c.add_argument("--scenario", default="normal")
    c.add_argument("--frames-per-bin", type=int, default=150, help="frames per 10 m altitude bin (default: 150)")
    c.add_argument("--seed", type=seed_arg, default=31337)
    c.add_argument("--weights", default="", help="CNN weights (default: the shipped ones)")
    c.set_defaults(func=run_calibrate)


def _train_arguments(t) -> None:
    from twin.detector_training import TrainConfig

    d = TrainConfig()
    t.add_argument("--scenario", default=d.scenario, help=f"whose map and camera settings (default: {d.scenario})")
    t.add_argument("--steps", type=int, default=d.steps, help=f"optimiser steps (default: {d.steps})")
    t.add_argument("--batch", type=int, default=d.batch, help=f"frames per step (default: {d.batch})")
    t.add_argument("--seed", type=seed_arg, default=d.seed)
    t.add_argument("--maps", type=int, default=d.maps,
                   help=f"generated training maps (twin.generator seed --map-seed) beside the scenario's "
                   f"(default: {d.maps})")
    t.add_argument("--map-seed", type=seed_arg, default=d.map_seed,
                   help=f"generator seed of the training maps (default: {d.map_seed})")
    t.add_argument("--hard-fraction", type=float, default=d.hard_fraction,
                   help=f"share of each batch replayed from frames it scored false alarms on "
                   f"(default: {d.hard_fraction})")
    t.add_argument("--width", type=int, default=d.width, help=f"channels of the first conv layer (default: {d.width})")
    t.add_argument("--flip", action=argparse.BooleanOptionalAction, default=d.flip,
                   help="mirror half the frames left-right (augmentation)")
    s = d.sampler
    t.add_argument("--vehicle-fraction", type=float, default=s.vehicle_fraction,
                   help=f"share of intruders in the training frames that are vehicles (default: {s.vehicle_fraction})")
    t.add_argument("--decoys-per-frame", type=float, default=s.decoys_per_frame,
                   help=f"mean decoys in view per training frame, Poisson (default: {s.decoys_per_frame:g})")
    t.add_argument("--visibility-m", type=_floats, default=s.visibility_m,
                   help="visibilities drawn uniformly per frame, comma-separated (default: "
                   f"{','.join(f'{v:g}' for v in s.visibility_m)})")
    t.add_argument("--rain-mm-per-h", type=_floats, default=s.rain_mm_per_h,
                   help="rain rates drawn uniformly per frame, comma-separated (default: "
                   f"{','.join(f'{v:g}' for v in s.rain_mm_per_h)})")


def _setup(scenario: str):
    import torch

    from twin.camera import Camera
    from twin.config import load_scenario
    from twin.terrain import build_map

    torch.set_num_threads(1)
    sc = load_scenario(scenario)
    return sc, Camera(sc.sensor, sc.map), build_map(sc.map, sc.source_path or sc.name)


def run_train(args) -> int:
    from tqdm import tqdm

    from twin.detector_training import TrainConfig, fit_logit_offset, generated_sources, train_cnn

    _check_train_args(args)
    out = output_file(args.out, force=args.force, label="--out")
    sc, camera, border_map = _setup(args.scenario)
    cfg = TrainConfig(seed=args.seed, steps=args.steps, batch=args.batch, scenario=args.scenario, maps=args.maps,
                      map_seed=args.map_seed, hard_fraction=args.hard_fraction, flip=args.flip, width=args.width,
                      sampler=replace(TrainConfig().sampler, vehicle_fraction=args.vehicle_fraction,
                                      decoys_per_frame=args.decoys_per_frame, visibility_m=args.visibility_m,
                                      rain_mm_per_h=args.rain_mm_per_h))
    t0 = time.perf_counter()
    sources = [(camera, border_map)] + generated_sources(sc.sensor, cfg.map_seed, cfg.maps)
    with tqdm(total=cfg.steps, desc="detector train", unit="step") as bar:
        def progress(loss):
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.4f}")

        net, losses = train_cnn(sources, cfg, progress)
    rng = np.random.default_rng(cfg.seed + CALIBRATION_SEED_OFFSET)
    offset = fit_logit_offset(net, sources, CALIBRATION_FRAMES, rng)
    write_weights(net, out, cfg, offset)
    n_params = sum(p.numel() for p in net.parameters())
    print(f"wrote {out} ({out.stat().st_size / 1024:.1f} KiB, {n_params} parameters) after "
          f"{time.perf_counter() - t0:.0f} s on {len(sources)} maps; loss first 50 steps "
          f"{sum(losses[:50]) / len(losses[:50]):.4f}, last 50 {sum(losses[-50:]) / len(losses[-50:]):.4f}; "
          f"calibrated logit offset {offset:.3f} (plain: {-np.log(cfg.pos_weight):.3f})")
    if args.heldout:
        _score_heldout(net, offset, sc, camera, border_map, args.heldout, cfg.seed)
    return 0


def _floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, not {text!r}") from None
    if not all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"expected finite numbers, not {text!r}")
    return values


def _check_train_args(args) -> None:
    from bordertwin.cli import CliError
    from twin.detector import MAX_WIDTH
    from twin.detector_training import HELDOUT_MAP_SEED

    if args.steps < 1 or args.batch < 1 or args.heldout < 0:
        raise CliError("--steps and --batch must be >= 1, --heldout >= 0")
    if not 0 <= args.maps <= 200:
        raise CliError(f"--maps must be within [0, 200], not {args.maps}")
    if not 1 <= args.width <= MAX_WIDTH:
        raise CliError(f"--width must be within [1, {MAX_WIDTH}], not {args.width}")
    if not 0.0 <= args.hard_fraction < 1.0:
        raise CliError(f"--hard-fraction must be within [0, 1), not {args.hard_fraction}")
    if not 0.0 <= args.vehicle_fraction <= 1.0:
        raise CliError(f"--vehicle-fraction must be within [0, 1], not {args.vehicle_fraction}")
    if not 0.0 <= args.decoys_per_frame <= 50.0:
        raise CliError(f"--decoys-per-frame must be within [0, 50], not {args.decoys_per_frame}")
    if min(args.visibility_m) <= 0.0:
        raise CliError(f"--visibility-m must be > 0 m, not {min(args.visibility_m)}")
    if min(args.rain_mm_per_h) < 0.0:
        raise CliError(f"--rain-mm-per-h must be >= 0, not {min(args.rain_mm_per_h)}")
    if args.maps and args.map_seed == HELDOUT_MAP_SEED:
        raise CliError(f"--map-seed {HELDOUT_MAP_SEED} is the held-out maps' seed (detector eval --maps); pick another")


def _score_heldout(net, offset: float, sc, camera, border_map, n: int, seed: int) -> None:
    from twin.detector import CNNDetector
    from twin.detector_training import evaluate, sample_frames

    seed += HELDOUT_SEED_OFFSET
    data = sample_frames(camera, border_map, n, np.random.default_rng(seed))
    det = CNNDetector(camera, net=net, logit_offset=offset).detect(data.frames, sc.sensor.threshold)
    o = evaluate(data, det)["overall"]
    print(f"held-out ({n} frames, seed {seed}): recall {o['recall']:.3f}, "
          f"precision {o['precision']:.3f}, false alarms/100 frames {o['false_alarms_per_100_frames']:.1f}")


def write_weights(net, out: Path, cfg, logit_offset: float | None = None) -> None:
    """The weights to ``out`` through a temporary file; their sha256 goes into the folder's ``SHA256SUMS``
    where it has one (the shipped ``twin/weights`` does, and loading checks it)."""
    from twin.detector import default_weights_path
    from twin.detector_training import save_weights
    from twin.digests import MANIFEST, record_digest

    tmp = out.with_name(out.name + ".tmp")
    save_weights(net, tmp, cfg, logit_offset)
    tmp.replace(out)
    if (out.parent / MANIFEST).is_file() or out.parent.resolve() == default_weights_path().parent.resolve():
        record_digest(out)


def _fmt(v: float, pct: bool = True) -> str:
    if v != v:
        return "     -"
    return f"{100 * v:5.1f}%" if pct else f"{v:6.1f}"


def print_tables(results: dict, frames: int, seed: int, threshold: float) -> None:
    print(f"held-out set: {frames} frames, seed {seed}, threshold {threshold}")
    names = list(results)
    head = "".join(f"  {n + ' R':>8} {n + ' P':>8} {n + ' FA':>8}" for n in names)
    for section in ("overall", "by_altitude", "by_visibility", "by_land_cover", "by_kind"):
        print(f"\n{section.replace('_', ' ')}")
        print(f"  {'bin':<16}{'frames':>7}{'truth':>7}{head}")
        rows = {"all": results[names[0]]["overall"]} if section == "overall" else results[names[0]][section]
        for key in rows:
            cells = ""
            for n in names:
                r = results[n]["overall"] if section == "overall" else results[n][section][key]
                fa = _fmt(r["false_alarms_per_100_frames"], False)
                cells += f"  {_fmt(r['recall']):>8} {_fmt(r['precision']):>8} {fa:>8}"
            print(f"  {key:<16}{rows[key]['frames']:>7}{rows[key]['intruders']:>7}{cells}")
    print("\nR recall, P precision, FA false alarms per 100 frames; truth: intruders in view")
    for n in names:
        print(f"{n}: average precision {results[n]['average_precision']:.3f} (all thresholds); "
              f"{100 * results[n]['decoy_false_alarm_fraction']:.0f}% of false alarms were on decoys")


def plot_recall(results: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for n, r in results.items():
        bins = r["by_altitude"]
        mids = [sum(float(x) for x in k.split(" ")[0].split("-")) / 2 for k in bins]
        ax.plot(mids, [b["recall"] for b in bins.values()], "o-", label=f"{n} recall")
        ax.plot(mids, [b["precision"] for b in bins.values()], "s--", alpha=0.6, label=f"{n} precision")
    ax.set_xlabel("altitude above ground (m)")
    ax.set_ylabel("per-frame fraction")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Intruder detection vs altitude (held-out frames)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_eval(args) -> int:
    from twin.detector import ClassicalDetector, CNNDetector
    from twin.detector_training import average_precision, evaluate, precision_recall_curve

    sc, camera, thr, data, where = _eval_frames(args)
    results, curves = {}, {}
    for det in (ClassicalDetector(camera), CNNDetector(camera, args.weights or sc.sensor.weights)):
        every = det.detect(data.frames, AP_FLOOR)
        results[det.name] = evaluate(data, every.above(thr))
        results[det.name]["average_precision"] = average_precision(data, every)
        curves[det.name] = precision_recall_curve(data, every)
    if args.json:
        print(to_json({"frames": args.frames, "seed": args.seed, "threshold": thr, "maps": where,
                       "results": results}))
    else:
        print(f"frames rendered over {where}")
        print_tables(results, args.frames, args.seed, thr)
    if args.plot:
        plot_recall(results, args.plot)
    if args.pr_plot:
        plot_pr(curves, thr, args.pr_plot)
    if not args.json:
        print("".join(f"wrote {p}\n" for p in (args.plot, args.pr_plot) if p), end="")
    return 0


def _eval_frames(args):
    """The scenario, its camera, the threshold, the held-out frames (over the scenario's map or generated ones)
    and where they were rendered, in words."""
    from bordertwin.cli import CliError
    from twin.detector_training import (
        HELDOUT_MAP_SEED,
        FrameSampler,
        generated_sources,
        sample_frames,
        sample_sources,
    )

    if args.frames < 1:
        raise CliError("--frames must be >= 1")
    if not 0 <= args.maps <= 200:
        raise CliError(f"--maps must be within [0, 200], not {args.maps}")
    if args.weights and not Path(args.weights).is_file():
        raise CliError(f"{args.weights}: no such weights file")
    inputs = [args.weights] if args.weights else []
    for plot, label in ((args.plot, "--plot"), (args.pr_plot, "--pr-plot")):
        if plot:
            output_file(plot, force=args.force, inputs=inputs, label=label)
    sc, camera, border_map = _setup(args.scenario)
    thr = sc.sensor.threshold if args.threshold is None else args.threshold
    if not 0.0 <= thr <= 1.0:
        raise CliError("--threshold must be within [0, 1]")
    rng = np.random.default_rng(args.seed)
    spec, weather = None, ""
    if args.own_weather:
        spec = FrameSampler(visibility_m=(sc.weather.visibility_m,), rain_mm_per_h=(sc.weather.rain_mm_per_h,))
        weather = f", in {sc.name}'s weather ({sc.weather.visibility_m:g} m, {sc.weather.rain_mm_per_h:g} mm/h)"
    if not args.maps:
        data = sample_frames(camera, border_map, args.frames, rng, spec)
        return sc, camera, thr, data, f"the {sc.name} map{weather}"
    seed = HELDOUT_MAP_SEED if args.map_seed is None else args.map_seed
    data = sample_sources(generated_sources(sc.sensor, seed, args.maps), args.frames, rng, spec)
    return sc, camera, thr, data, f"{args.maps} generated maps (seed {seed}){weather}"


def plot_pr(curves: dict, threshold: float, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    for n, (rec, prec, thr) in curves.items():
        ax.plot(rec, prec, label=n)
        if len(thr) and thr.min() <= threshold:
            k = int(np.searchsorted(-thr, -threshold, side="right")) - 1
            ax.plot(rec[k], prec[k], "o", color=ax.lines[-1].get_color())
    ax.set_xlabel("recall (intruders in view)")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(title=f"dot: threshold {threshold:g}", fontsize=8)
    ax.set_title("Per-frame precision-recall (held-out frames)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_calibrate(args) -> int:
    from bordertwin.cli import CliError
    from twin.detector import CNNDetector
    from twin.detector_training import CALIBRATED_KEYS, calibrate_analytic

    if args.frames_per_bin < 10:
        raise CliError("--frames-per-bin must be >= 10")
    sc, camera, border_map = _setup(args.scenario)
    cnn = CNNDetector(camera, args.weights or sc.sensor.weights)
    fit = calibrate_analytic(camera, border_map, cnn, np.random.default_rng(args.seed), args.frames_per_bin,
                             sc.sensor.threshold)
    curve = ", ".join(f"{k} m {100 * v:.0f}%" for k, v in fit["measured_recall_by_altitude"].items())
    print(f"CNN per-frame recall on open ground, clear weather ({fit['frames']} frames, seed {args.seed}): {curve}")
    print("[sensor]")
    for k in CALIBRATED_KEYS:
        print(f"{k} = {fit[k]:.4g}")
    return 0
