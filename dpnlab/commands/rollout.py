"""Pictures of a policy from a run's checkpoint: frame strips and GIFs of a greedy episode (the
paper's Figs. 4, 8, 10) and Grad-CAM heat maps of the chosen actions (Fig. 12).

``dpnlab rollout run=<MLflow run id | run dir | checkpoint file>`` and ``dpnlab gradcam
run=...`` (:func:`main`, :func:`gradcam_main`) load the checkpoint the way ``resume=`` does
(:mod:`dpnlab.store.lookup`: the same lookup, the same config rebuilt from the checkpoint), build only
the env and the agent (no memory, no demonstrations: nothing else is needed to act, and
``init=demo`` runs would otherwise record demos again), play one greedy episode and write the
pictures under ``<run dir>/rollout/``. The same files are logged as artifacts of the run's
MLflow run under ``figures/``, without touching its status: a FINISHED run stays FINISHED
(``Tracker.attach`` would mark it RUNNING, so it is not used).

Every frame carries its step and step reward, drawn with PIL onto a banner above the picture
(:func:`annotate`), so the strip PNG is the annotated frames side by side, pixel for pixel, and
``rollout.json`` beside it holds the actions and rewards the labels were drawn from.

Bad input (unknown key, no such run / dir / store, corrupt checkpoint) is one line
``dpnlab: error: ...`` naming the key or file, exit code 2, and nothing is written.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dpnlab.agents import agent_class
from dpnlab.config import Config
from dpnlab.envs import Episode, make_env, play_greedy, resolve_device, strip_seed
from dpnlab.errors import ConfigError, InputError
from dpnlab.pictures.gradcam import (
    DEFAULT_TARGET,
    TARGETS,
    gradcam_maps,
    overlay,
)
from dpnlab.pictures.strips import (
    GIF_MS,
    annotate,
    frame_label,
    run_title,
    save_gif,
    save_png,
    strip_image,
    strip_steps,
)
from dpnlab.rundir import CHECKPOINT, GROUP, JOB, ROLLOUT, SEED_DIRS, writable_target
from dpnlab.seeds.precision import cpu_float_mode
from dpnlab.store import lookup
from dpnlab.store.archive_read import portable
from dpnlab.store.sqlite_store import sqlite_path
from dpnlab.store.tracking import Tracker, default_uri
from dpnlab.value_checks import key_values

# the keys (key=value) each command takes
KEYS = ("run", "tracking.uri", "seed", "out", "frames", "threads", "device")
GRADCAM_KEYS = (*KEYS, "target")
GRID_COLS = 6         # Grad-CAM grid: columns
GRID_SCALE = 3        # Grad-CAM grid: nearest-neighbour upscaling of the 84 px observations


# ---------------------------------------------------------------------------- arguments
def parse_args(argv: Sequence[str], keys: Sequence[str] = KEYS) -> dict[str, str]:
    """``key=value`` pairs of ``keys``, checked; ``run`` is required."""
    args = dict(key_values(argv, keys, "gradcam" if "target" in keys else "rollout", error=InputError))
    if args.get("target", DEFAULT_TARGET) not in TARGETS:
        raise InputError(f"target: must be one of {', '.join(TARGETS)}, got {args['target']!r}")
    if not args.get("run"):
        raise InputError("run: required (an MLflow run id, a run dir or a checkpoint file)")
    for key, low in (("seed", 0), ("frames", 1), ("threads", 1)):
        if key in args:
            try:
                number = int(args[key])
            except ValueError:
                number = low - 1
            if number < low:
                raise InputError(f"{key}: must be an integer >= {low}, got {args[key]!r}")
    return args


# ---------------------------------------------------------------------------- loading
@dataclass
class Loaded:
    """A run's checkpoint, its config and where its outputs go."""
    cfg: Config
    state: dict
    run_dir: Path
    run_id: str
    uri: str


def load_run(target: str, uri: str | None = None) -> Loaded:
    """The checkpoint named by ``target`` (MLflow run id, run dir or checkpoint file) and the
    config it was trained with, through :func:`dpnlab.store.lookup.load` (so the lookup and the config
    rebuild are the ones ``resume=`` uses, not a copy of them).

    The tracking URI, unless given: the one the run was logged to (``job.json`` in its dir, else
    the checkpoint's ``tracking.uri``), else the default store. The run must exist there, since
    its artifacts go to it.
    """

    _refuse_group(Path(target))
    try:
        cfg, state = lookup.load(target, uri)
    except ConfigError as err:   # its messages name the key `resume`: here it is `run`
        msg = str(err)
        raise InputError("run:" + msg.removeprefix("resume:") if msg.startswith("resume:") else msg) from None
    run_dir = Path(state["path"]).resolve().parent
    run_id = state.get("run_id")
    if not run_id:
        raise InputError(f"run: checkpoint {state['path']} names no MLflow run")
    if uri is None:
        job = run_dir / JOB
        try:
            uri = json.loads(job.read_text()).get("tracking_uri") if job.is_file() else None
        except (OSError, ValueError):
            uri = None
        uri = uri or cfg.tracking.uri or default_uri()
    db = sqlite_path(uri)
    if db is not None and not db.is_file():
        raise InputError(f"tracking.uri: no MLflow store at {uri} (run {run_id} of {state['path']})")
    from mlflow.tracking import MlflowClient
    try:
        MlflowClient(uri).get_run(run_id)
    except Exception:
        raise InputError(f"run: no MLflow run {run_id} in {uri} (give its store with tracking.uri=)") from None
    return Loaded(cfg, state, run_dir, run_id, uri)


def _refuse_group(path: Path) -> None:
    """A group job's dir (``seeds=[...]``: ``group.json`` and one ``seed<s>/`` per seed) holds no
    checkpoint of its own: name the seeds' dirs it holds, one of which is the run to show."""
    if not path.is_dir() or (path / CHECKPOINT).is_file():
        return
    try:
        dirs = [str(d) for d in json.loads((path / GROUP).read_text())["dirs"]]
    except (OSError, ValueError, KeyError, TypeError):
        dirs = [d.name for d in path.glob(SEED_DIRS) if d.is_dir() and d.name[4:].isdigit()]
    dirs = sorted(dirs, key=lambda d: (len(d), d))
    if dirs:
        raise InputError(f"run: {path} is a group of seeds, one run per seed dir ({', '.join(d + '/' for d in dirs)}): "
                         f"give one, e.g. run={path / dirs[0]}")


def build_agent(cfg: Config, state: dict):
    """The checkpoint's agent, with its weights, and nothing else of :class:`dpnlab.seed_run.Run`."""
    import torch

    torch.set_num_threads(cfg.threads)
    cpu_float_mode(cfg.flush_denormal)   # the arithmetic the run trained and evaluated with
    env = make_env(cfg)
    try:
        obs_shape, n_actions = tuple(env.observation_space.shape), int(env.action_space.n)
    finally:
        env.close()
    agent = agent_class(cfg.algo.family)(cfg, obs_shape, n_actions, resolve_device(cfg.device), cfg.total_steps)
    try:
        agent.load_state_dict(state["agent"])
    except (RuntimeError, KeyError, ValueError, TypeError) as err:   # weights of another network (shape, keys)
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise InputError(f"run: checkpoint {state['path']}: its network does not match its config ({first})") from None
    return agent


# ---------------------------------------------------------------------------- commands
def _prepare(argv: Sequence[str], keys: Sequence[str]) -> tuple[dict[str, str], Loaded, Path]:
    args = parse_args(argv, keys)
    loaded = load_run(args["run"], args.get("tracking.uri") or None)
    if "threads" in args:
        loaded.cfg.threads = int(args["threads"])
    if args.get("device"):   # a run trained on cuda, looked at on a laptop: device=cpu
        loaded.cfg.device = args["device"]
        try:
            resolve_device(args["device"])
        except (ConfigError, RuntimeError) as err:
            raise InputError(f"device: {err}".replace("device: device: ", "device: ")) from None
    out = Path(args["out"]).resolve() if args.get("out") else loaded.run_dir / ROLLOUT
    if out.exists() and not out.is_dir():
        raise InputError(f"out: {out} exists and is not a directory")
    why = writable_target(out)
    if why:
        raise InputError(f"out: cannot write to {out} ({why})")
    return args, loaded, out


def _log(loaded: Loaded, files: dict[str, list[Path]]) -> None:
    """Artifacts of the existing run (``{artifact dir: files}``); its status is left as it is."""
    tracker = Tracker(loaded.uri, loaded.cfg.tracking.experiment or loaded.cfg.task.experiment,
                      loaded.cfg.tracking.artifacts)
    tracker.run_id = loaded.run_id    # not attach(): that would set the run RUNNING
    for artifact_dir, paths in files.items():
        for p in paths:
            tracker.log_artifact(p, artifact_dir)


def _command(argv: Sequence[str], body, keys: Sequence[str]) -> int:
    """Everything that can fail on the user's input runs before the first file is written."""
    try:
        args, loaded, out = _prepare(argv, keys)
        agent = build_agent(loaded.cfg, loaded.state)
        seed = strip_seed(loaded.cfg, int(args["seed"]) if "seed" in args else None)
        episode = play_greedy(loaded.cfg, agent, seed)
        files = body(args, loaded, agent, episode, out)
    except (InputError, ConfigError) as err:
        print(f"dpnlab: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:   # the pictures could not be written after all (a full disk, a folder gone)
        print(f"dpnlab: error: out: cannot write to {err.filename or 'the output folder'} ({err.strerror or err})",
              file=sys.stderr)
        return 1
    _log(loaded, files)
    for paths in files.values():
        for p in paths:
            print(p)
    print(f"logged to MLflow run {loaded.run_id} (figures/) at {loaded.uri}")
    return 0


def _rollout(args: dict[str, str], loaded: Loaded, agent, ep: Episode, out: Path) -> dict[str, list[Path]]:
    tiles = [annotate(f, frame_label(k, ep.rewards[k - 1] if k else None)) for k, f in enumerate(ep.frames)]
    shown = strip_steps(len(tiles), int(args.get("frames", 12)))
    title = run_title(loaded.cfg, f"greedy episode, mean step reward {np.mean(ep.rewards):+.3f}")
    out.mkdir(parents=True, exist_ok=True)
    strip = save_png(strip_image([tiles[k] for k in shown], title), out / "rollout_strip.png")
    gif = save_gif(tiles, out / "rollout.gif")
    record = out / "rollout.json"
    # the checkpoint as a path of no machine (from its runs/ folder on): the record is committed beside reports
    record.write_text(json.dumps({"run_id": loaded.run_id, "checkpoint": portable(str(loaded.state["path"])),
                                  "reset_seed": ep.seed, "actions": ep.actions, "rewards": ep.rewards,
                                  "strip_frames": shown, "gif_ms": GIF_MS}, indent=1))
    return {"figures": [strip, gif, record]}


def _gradcam(args: dict[str, str], loaded: Loaded, agent, ep: Episode, out: Path) -> dict[str, list[Path]]:
    if loaded.cfg.algo.family == "random":
        raise InputError(f"run: algo={loaded.cfg.algo.name} acts at random: there is no decision to explain")
    if not ep.actions:
        raise InputError(f"run: the greedy episode of {loaded.state['path']} has no steps")
    target = args.get("target", DEFAULT_TARGET)
    maps = gradcam_maps(agent.net, ep.observations, ep.actions, target)
    blank = int((maps.max(axis=(1, 2)) <= 0).sum())
    if blank:
        hint = " (try target=margin: see dpnlab.pictures.gradcam.ActionMargin)" if target == "action" else ""
        print(f"dpnlab: warning: the Grad-CAM map is zero everywhere on {blank} of {len(maps)} steps: "
              f"no positive evidence for the chosen action{hint}", file=sys.stderr)
    overlays = [overlay(o, m) for o, m in zip(ep.observations, maps)]
    out.mkdir(parents=True, exist_ok=True)
    stem = "gradcam" if target == DEFAULT_TARGET else f"gradcam_{target}"   # both kinds can sit side by side
    (out / stem).mkdir(exist_ok=True)
    steps = [save_png(im, out / stem / f"{stem}_t{k:02d}.png") for k, im in enumerate(overlays)]
    shown = strip_steps(len(overlays), int(args.get("frames", 12)))
    tiles = [annotate(np.kron(overlays[k], np.ones((GRID_SCALE, GRID_SCALE, 1), np.uint8)),
                      f"t={k} a={ep.actions[k]} r={ep.rewards[k]:+.3f}") for k in shown]
    empty = np.full_like(tiles[0], 255)
    rows = [tiles[i:i + GRID_COLS] for i in range(0, len(tiles), GRID_COLS)]
    rows = [r + [empty] * (len(rows[0]) - len(r)) for r in rows]
    grid_rows = [strip_image(r, run_title(loaded.cfg, f"Grad-CAM ({target}) of the greedy action") if i == 0 else "")
                 for i, r in enumerate(rows)]
    grid = save_png(np.concatenate(grid_rows, axis=0), out / f"{stem}_grid.png")
    data = out / f"{stem}.npz"
    np.savez_compressed(data, maps=maps, observations=np.stack(ep.observations),
                        actions=np.asarray(ep.actions), rewards=np.asarray(ep.rewards), reset_seed=ep.seed,
                        target=target)
    return {"figures": [grid, data], f"figures/{stem}": steps}


def main(argv: list[str]) -> int:
    """``dpnlab rollout run=... [tracking.uri=] [seed=] [out=] [frames=12] [threads=] [device=]``: the
    strip PNG (``frames`` of the episode), the GIF (all of it) and ``rollout.json``."""
    return _command(argv, _rollout, KEYS)


def gradcam_main(argv: list[str]) -> int:
    """``dpnlab gradcam run=... [target=margin|action] [tracking.uri=] [seed=] [out=] [frames=12]
    [threads=] [device=]``: one overlay PNG per step at the observation's size, a grid of ``frames`` of
    them, the maps (npz). The layer is the net's last conv, after its ReLU
    (:func:`dpnlab.pictures.gradcam.cam_layer`)."""
    return _command(argv, _gradcam, GRADCAM_KEYS)
