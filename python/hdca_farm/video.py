"""Render a policy's evaluation episodes to a video: ``hdca-farm eval ... --video FILE.mp4`` runs
``python -m hdca_farm.video``.

The episodes are ``hdca-farm eval``'s (the same seeds and initial states, see ``api``), rendered
offscreen with Gymnasium's ``rgb_array`` mode: MuJoCo through EGL (the binary retries with
OSMesa when EGL is missing), Box2D through pygame. Frames go to imageio's ffmpeg writer, whose
wheel bundles its own ffmpeg. It prints eval's summary (text, or JSON with ``--json``) on stdout.

Exit codes: 0 done, 2 bad arguments, 3 no offscreen GL (the caller may retry with another
``MUJOCO_GL``), 1 anything else.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from typing import Any

NO_GL = 3


def log(msg: str) -> None:
    print(f"hdca_farm.video: {msg}", file=sys.stderr, flush=True)


def make_env(gym_id: str, width: int | None, height: int | None, task_kwargs: dict | None = None) -> Any:
    import gymnasium as gym

    spec = gym.spec(gym_id)
    mujoco = "mujoco" in str(spec.entry_point)
    kwargs: dict = {"render_mode": "rgb_array", **(task_kwargs or {})}
    if width is not None or height is not None:
        if not mujoco:
            raise ValueError(f"{gym_id} renders at its own size; --width and --height are for MuJoCo tasks")
        kwargs.update(width=width or 480, height=height or 480)
    env = gym.make(gym_id, **kwargs)
    if mujoco:
        # Gymnasium's default free camera stays put while the robot runs out of the picture; the
        # models' own "track" camera follows its centre of mass.
        import mujoco as mj

        if mj.mj_name2id(env.unwrapped.model, mj.mjtObj.mjOBJ_CAMERA, "track") >= 0:
            env.close()
            env = gym.make(gym_id, camera_name="track", **kwargs)
    return env


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hdca_farm.video", description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="policy file or run directory")
    ap.add_argument("--out", required=True, help="video file (.mp4, .webm, .gif: by extension)")
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--width", type=int)
    ap.add_argument("--height", type=int)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--task-kwargs", help="a native task's changed [task] arguments, as JSON (hdca-farm eval passes them)")
    ap.add_argument("--reset", help="the native task's reset rule with those arguments, as JSON (from hdca-farm eval)")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        log("--episodes must be at least 1")
        return 2
    for name in ("width", "height"):
        v = getattr(args, name)
        if v is not None and not 16 <= v <= 4096:
            log(f"--{name} {v} is outside 16..4096")
            return 2

    import imageio.v2 as imageio
    import numpy as np

    from .api import eval_seeds, load_policy
    from .envs import task_kwargs

    try:
        policy = load_policy(args.policy)
    except ValueError as e:
        log(str(e))
        return 2
    try:
        kwargs = task_kwargs(json.loads(args.task_kwargs)) if args.task_kwargs else None
        if args.reset:
            policy.use_reset(json.loads(args.reset))
        env = make_env(policy.gym_id, args.width, args.height, kwargs)
    except ValueError as e:
        log(str(e))
        return 2
    gl = os.environ.get("MUJOCO_GL", "default")
    try:
        # The first frame is where a missing GL shows up: say so in one line, no traceback.
        policy.reset(env, eval_seeds(args.seed, 1)[0])
        first = env.render()
    except Exception as e:  # noqa: BLE001 - GL loaders raise many kinds of errors
        log(f"cannot render offscreen with MUJOCO_GL={gl}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
        # A renderer that never got a GL context raises again in its destructor at exit (a
        # traceback after our one line): leave without running destructors.
        sys.stderr.flush()
        os._exit(NO_GL)
    fps = int(env.metadata.get("render_fps") or 30)
    returns, steps, frames = [], [], 0
    shape = first.shape
    writer = imageio.get_writer(args.out, fps=fps, macro_block_size=1) if args.out.endswith((".mp4", ".webm", ".mkv", ".avi")) else imageio.get_writer(args.out, fps=fps)
    try:
        for seed in eval_seeds(args.seed, args.episodes):
            obs = policy.reset(env, seed)
            writer.append_data(np.asarray(env.render()))
            frames += 1
            total, n, done = 0.0, 0, False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(policy(obs))
                total += float(reward)
                n += 1
                done = terminated or truncated
                writer.append_data(np.asarray(env.render()))
                frames += 1
            returns.append(total)
            steps.append(n)
    finally:
        writer.close()
        env.close()  # before the interpreter exits: the default teardown prints EGL tracebacks
    mean = statistics.fmean(returns)
    std = statistics.stdev(returns) if len(returns) > 1 else 0.0
    log(f"wrote {args.out}: {frames} frames of {shape[1]}x{shape[0]} at {fps} fps ({args.episodes} episode(s), MUJOCO_GL={gl})")
    if args.json:
        print(json.dumps({"task": policy.task, "episodes": args.episodes, "seed": args.seed, "mean": mean, "std": std,
                          "returns": returns, "steps": steps, "video": args.out, "frames": frames,
                          "width": int(shape[1]), "height": int(shape[0]), "fps": fps}))
    else:
        print(f"{policy.task}: {args.episodes} episodes, return {mean:.3f} ± {std:.3f} (sample std); video {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
