"""Camera sensor throughput: frames rendered/s, detector frames/s (batched), env agent-steps/s.

    .venv/bin/python bench/camera.py [--steps 100] [--sizes 10,50] [--batch 50] [--worlds 8]

One thread for torch and OpenCV (the target is for one core). Rates are given per
wall-clock second and per CPU second of this process (``time.process_time``),
which is the fairer figure when other jobs share the machine. Renders ``--batch``
frames per call at random poses over ``normal`` (people, vehicles, decoys in view)
and times the renderer, the classical detector and the CNN detector on them. Then
steps ``normal`` at each swarm size with every drone scanning (and flying at
random), with ``sensor.kind = "camera"`` (CNN and classical) and with the
analytic sensor, in the same run, as the PettingZoo env and as the batched twin
(``--worlds`` K worlds, one detector call for all their frames). Target (issue 13):
>= 3,000 agent-steps/s at 50 drones, all scanning, camera + CNN.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
import torch

import twin
from twin.camera import VEHICLE, Camera, SceneObjects
from twin.detector import ClassicalDetector, CNNDetector
from twin.detector_training import sample_frames
from twin.terrain import build_map


def time_env(env, steps: int, seed: int = 0) -> float:
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    agents = list(env.possible_agents)
    pre = []
    for _ in range(steps):
        a = rng.uniform(-1, 1, (len(agents), 5)).astype(np.float32)
        a[:, 2] = rng.uniform(-0.3, 0.3, len(agents))
        a[:, 3] = 1.0  # every drone scanning
        pre.append({ag: a[i] for i, ag in enumerate(agents)})
    n = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(steps):
        if not env.agents:
            env.reset(seed=seed + k + 1)
        live = env.agents
        env.step({ag: pre[k][ag] for ag in live})
        n += len(live)
    return n / (time.perf_counter() - t0), n / (time.process_time() - c0)


def time_batch(scenario, k: int, steps: int, seed: int = 0) -> tuple[float, float]:
    """(agent-steps/s, per CPU second) of a K-world BatchEnv, every drone scanning."""
    from twin.vector import BatchEnv

    env = BatchEnv(scenario, list(range(seed, seed + k)))
    _, alive, _ = env.reset()
    rng = np.random.default_rng(seed)
    pre = rng.uniform(-1, 1, (steps, k, env.n, 5)).astype(np.float32)
    pre[..., 2] = rng.uniform(-0.3, 0.3, pre.shape[:3])
    pre[..., 3] = 1.0
    n = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for s in range(steps):
        n += int(alive.sum())
        (_, alive, _), _ = env.step(pre[s])
    return n / (time.perf_counter() - t0), n / (time.process_time() - c0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--sizes", default="10,50")
    ap.add_argument("--batch", type=int, default=50)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--worlds", type=int, default=8, help="K of the batched rows (0: leave them out)")
    ap.add_argument("--compare-weights", default="", help="also time the CNN and camera + cnn with these weights "
                                                          "(e.g. an earlier detector_cnn.pt), in the same run")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    sc = twin.load_scenario("normal")
    cam = Camera(sc.sensor, sc.map)
    m = build_map(sc.map)
    rng = np.random.default_rng(0)
    data = sample_frames(cam, m, args.batch, rng)
    fr = data.frames
    speed = np.full(args.batch, 10.0)
    vis = np.full(args.batch, 1e4)
    zero = np.zeros(args.batch)
    objs_xy = data.intruder_xy
    is_vehicle = (data.intruder_kind == VEHICLE).astype(int)
    objs = SceneObjects.from_world(np.arange(len(objs_xy)), objs_xy, is_vehicle, data.decoy_xy)
    frames = args.reps * args.batch

    def timed(fn):
        fn()
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(args.reps):
            fn()
        return frames / (time.perf_counter() - t0), frames / (time.process_time() - c0)

    rows = [("render (twin.camera)", *timed(lambda: cam.render(fr.poses, speed, vis, zero, zero, objs, rng)))]
    dets = [("classical", ClassicalDetector(cam)), ("cnn", CNNDetector(cam))]
    if args.compare_weights:
        dets.append(("cnn (compared)", CNNDetector(cam, args.compare_weights)))
    for name, det in dets:
        rows.append((f"detect {name}", *timed(lambda det=det: det.detect(fr, sc.sensor.threshold))))
    print(f"frames of {cam.res} x {cam.res} px, batches of {args.batch}, 1 thread; "
          "per wall second and per CPU second of this process")
    print(f"{'stage':<24}{'frames/s':>12}{'frames/cpu-s':>14}{'cpu-ms/batch':>14}")
    for name, fps, cps in rows:
        print(f"{name:<24}{fps:>12.0f}{cps:>14.0f}{1000 * args.batch / cps:>14.1f}")
    print(f"\n{'sensor':<22}{'N':>5}{'agent-steps/s':>16}{'per cpu-s':>12}{'cpu-us/agent-step':>19}")
    for n in (int(s) for s in args.sizes.split(",")):
        variants = [("camera + cnn", {"sensor.kind": "camera"}),
                    ("cnn, no tracking", {"sensor.kind": "camera", "tracking.enabled": False}),
                    ("camera + classical", {"sensor.kind": "camera", "sensor.detector": "classical"}),
                    ("analytic", {"sensor.kind": "analytic"})]
        if args.compare_weights:
            variants.insert(1, ("cnn (compared)", {"sensor.kind": "camera", "sensor.weights": args.compare_weights}))
        for label, over in variants:
            env = twin.make_env(sc, n_drones=n, max_steps=10**6, **over)
            asps, cpu = time_env(env, args.steps)
            print(f"{label:<22}{n:>5}{asps:>16.0f}{cpu:>12.0f}{1e6 / cpu:>19.1f}")
            if args.worlds > 0:
                asps, cpu = time_batch(env.scenario, args.worlds, max(5, args.steps // args.worlds))
                print(f"{label + f' K={args.worlds}':<22}{n:>5}{asps:>16.0f}{cpu:>12.0f}{1e6 / cpu:>19.1f}")


if __name__ == "__main__":
    main()
