"""Demonstration files: record (scripted or human), save atomically, validate on load.

A demonstration file is an ``.npz`` holding L transitions (obs, actions, rewards, next_obs,
terminated) and a JSON ``meta`` record of where they came from (env id, action count,
observation shape, task parameters). :func:`load` checks every field, so a file of another
task, of another action count, truncated or with NaN rewards is refused with one line
naming the file, before any run starts.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
import zipfile
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from dpnlab.errors import DemoError
from dpnlab.memory import Batch
from dpnlab.rundir import atomic_path, writable_target

FORMAT_VERSION = 1
KEYS = ("obs", "actions", "rewards", "next_obs", "terminated")


Chooser = Callable[[gym.Env, np.random.Generator], int]


def scripted_chooser(env: gym.Env, rng: np.random.Generator) -> int:
    return int(env.unwrapped.demo_action(rng))


def human_chooser(env: gym.Env, rng: np.random.Generator, view: Path | None = None) -> int:
    """Show the current image with the numbered pick/drop grids and read the choice at a prompt.

    The image is written to ``view`` (a PNG a person keeps open: most viewers reload it); with
    a display, matplotlib also shows it in a window.
    """
    import matplotlib
    if not os.environ.get("DISPLAY"):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    u = env.unwrapped
    img = u.render_grid() if hasattr(u, "render_grid") else u.render()
    view = view or (Path("runs") / "demo_view.png")
    view.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(view, img)
    if os.environ.get("DISPLAY"):
        plt.figure("dpnlab demo")
        plt.clf()
        plt.imshow(img)
        plt.axis("off")
        plt.pause(0.01)
    n = u.action_space.n
    two_part = hasattr(u, "render_grid")   # pick-and-drop tasks: two numbers from the drawn grids
    prompt = (f"[view: {view}] pick and drop numbers (e.g. '2 5'), or an action 0..{n - 1} with 'a N': "
              if two_part else f"[view: {view}] action 0..{n - 1}: ")
    while True:
        text = input(prompt).strip()   # EOF / Ctrl-C end the recording (see record)
        try:
            parts = text.split()
            if two_part and len(parts) == 2 and parts[0] != "a":
                a = int(u.action_index(int(parts[0]), int(parts[1])))
            else:
                a = int(parts[-1])
            if 0 <= a < n:
                print(f"  -> {u.action_meaning(a)}")
                return a
        except (ValueError, IndexError):
            pass
        print(f"  not understood: {text!r}")


def record(env: gym.Env, n_samples: int, steps: int, seed: int, chooser: Chooser = scripted_chooser,
           on_step: Callable[[int], None] | None = None) -> Batch:
    """``n_samples`` transitions in episodes of ``steps`` steps, chosen by ``chooser``."""
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {k: [] for k in KEYS}
    episode = 0
    while len(rows["actions"]) < n_samples:
        obs, _ = env.reset(seed=int(np.random.SeedSequence([seed, 7, episode]).generate_state(1)[0]))
        episode += 1
        for _ in range(steps):
            try:
                a = chooser(env, rng)
            except (EOFError, KeyboardInterrupt):   # a person stops early: keep what was recorded
                if not rows["actions"]:
                    raise DemoError("demo recording stopped before any transition was recorded") from None
                print(f"\nstopped: keeping the {len(rows['actions'])} transitions recorded so far")
                return _to_batch(rows)
            nobs, r, term, trunc, _ = env.step(a)
            for k, v in zip(KEYS, (obs, a, r, nobs, term)):
                rows[k].append(v)
            if on_step:
                on_step(len(rows["actions"]))
            obs = nobs
            if term or trunc or len(rows["actions"]) >= n_samples:
                break
    return _to_batch(rows)


def _to_batch(rows: dict[str, list]) -> Batch:
    return Batch(torch.from_numpy(np.stack(rows["obs"]).astype(np.uint8)),
                 torch.tensor(rows["actions"], dtype=torch.long),
                 torch.tensor(rows["rewards"], dtype=torch.float32),
                 torch.from_numpy(np.stack(rows["next_obs"]).astype(np.uint8)),
                 torch.tensor(rows["terminated"], dtype=torch.float32))


def env_meta(env: gym.Env, env_id: str, task_kwargs: dict) -> dict:
    return {"format": FORMAT_VERSION, "env_id": env_id, "n_actions": int(env.action_space.n),
            "obs_shape": list(env.observation_space.shape), "task": task_kwargs}


def check_out(path: Path) -> None:
    """:class:`DemoError` unless ``path`` can be written: checked before a person starts typing."""
    path = Path(path)
    if path.is_dir():
        raise DemoError(f"demo.out {path}: is a directory; give a file name, e.g. {path / 'demo.npz'}")
    why = writable_target(path)
    if why:
        raise DemoError(f"demo.out {path}: {why}")


def save_or_fallback(path: Path, batch: Batch, meta: dict, fallback_dir: Path) -> tuple[Path, str | None]:
    """Save to ``path``; if that fails, to a new file in ``fallback_dir`` (else the temp folder).

    Recorded transitions may be a person's hour of typing: they are never dropped. Returns
    where they went and, when it was not ``path``, why."""
    try:
        return save(path, batch, meta), None
    except OSError as err:
        why = f"{type(err).__name__}: {err.strerror or err}"
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for folder in (Path(fallback_dir), Path(tempfile.gettempdir())):
        try:
            return save(folder / f"unsaved-demo-{stamp}-{os.getpid()}.npz", batch, meta), why
        except OSError:
            continue
    raise DemoError(f"demo.out {path}: could not be written ({why}), nor a fallback file in "
                    f"{fallback_dir} or {tempfile.gettempdir()}")


def save(path: Path, batch: Batch, meta: dict) -> Path:
    """Write atomically (temp file in the same folder, then rename): never a half file."""
    path = Path(path)
    with atomic_path(path, suffix=".npz.tmp") as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, obs=batch.obs.numpy(), actions=batch.actions.numpy(),
                            rewards=batch.rewards.numpy(), next_obs=batch.next_obs.numpy(),
                            terminated=batch.terminated.numpy(), meta=np.array(json.dumps(meta)))
    return path


def load(path: str | Path, expected: dict) -> Batch:
    """Load and validate against ``expected`` (from :func:`env_meta`); :class:`DemoError` if unusable."""
    p = Path(path)
    name = str(path)
    if p.is_dir():
        raise DemoError(f"demo file {name}: is a directory, not a demo file (give the .npz file in it)")
    if not p.is_file():
        raise DemoError(f"demo file {name}: not found")
    if not os.access(p, os.R_OK):
        raise DemoError(f"demo file {name}: cannot be read (permission denied)")
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = [k for k in (*KEYS, "meta") if k not in z.files]
            if missing:
                raise DemoError(f"demo file {name}: missing arrays {', '.join(missing)}")
            arrays = {k: z[k] for k in (*KEYS, "meta")}
    except DemoError:
        raise
    except PermissionError:
        raise DemoError(f"demo file {name}: cannot be read (permission denied)") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise DemoError(f"demo file {name}: corrupt or truncated ({type(err).__name__})") from None
    try:
        meta = json.loads(str(arrays["meta"]))
    except json.JSONDecodeError:
        raise DemoError(f"demo file {name}: unreadable metadata") from None
    if meta.get("env_id") != expected["env_id"]:
        raise DemoError(f"demo file {name}: recorded on {meta.get('env_id')}, this run is {expected['env_id']}")
    if meta.get("n_actions") != expected["n_actions"]:
        raise DemoError(f"demo file {name}: {meta.get('n_actions')} actions, this task has {expected['n_actions']}")
    obs, nobs = arrays["obs"], arrays["next_obs"]
    shape = tuple(expected["obs_shape"])
    n = len(arrays["actions"])
    if n == 0:
        raise DemoError(f"demo file {name}: holds no transitions")
    for k in ("obs", "next_obs"):
        a = arrays[k]
        if a.dtype != np.uint8:
            raise DemoError(f"demo file {name}: {k} has dtype {a.dtype}, expected uint8")
        if a.shape != (n, *shape):
            raise DemoError(f"demo file {name}: {k} has shape {a.shape}, expected {(n, *shape)}")
    acts = arrays["actions"]
    if not np.issubdtype(acts.dtype, np.integer) or acts.ndim != 1:
        raise DemoError(f"demo file {name}: actions must be a 1-D integer array, got {acts.dtype} {acts.shape}")
    if acts.min() < 0 or acts.max() >= expected["n_actions"]:
        raise DemoError(f"demo file {name}: action out of range [0, {expected['n_actions']}): "
                        f"min {acts.min()}, max {acts.max()}")
    for k in ("rewards", "terminated"):
        a = arrays[k]
        if a.shape != (n,):
            raise DemoError(f"demo file {name}: {k} has shape {a.shape}, expected ({n},)")
        if not np.all(np.isfinite(a.astype(np.float64))):
            raise DemoError(f"demo file {name}: {k} contains NaN or inf")
    return Batch(torch.from_numpy(obs), torch.from_numpy(acts.astype(np.int64)),
                 torch.from_numpy(arrays["rewards"].astype(np.float32)), torch.from_numpy(nobs),
                 torch.from_numpy(arrays["terminated"].astype(np.float32)))


def generator_key(env: gym.Env) -> dict:
    """Everything that makes scripted demonstrations besides (L, T, seed): the env's full
    constructor arguments *with their defaults* (a changed default changes the demos) and a
    hash of the source of the env package and of this module (a changed demonstrator too)."""
    import inspect

    u = env.unwrapped
    args = {}
    for name, param in inspect.signature(type(u).__init__).parameters.items():
        if name != "self" and param.kind in (param.POSITIONAL_OR_KEYWORD, param.KEYWORD_ONLY):
            value = getattr(u, name, param.default)
            args[name] = value if isinstance(value, (int, float, str, bool, type(None))) else repr(value)
    package = Path(inspect.getsourcefile(type(u))).resolve().parent
    while (package.parent / "__init__.py").is_file():
        package = package.parent
    code = hashlib.sha1()
    for f in sorted([*package.rglob("*.py"), Path(__file__).resolve()]):
        code.update(f.read_bytes())
    return {"class": f"{type(u).__module__}.{type(u).__name__}", "args": args, "code": code.hexdigest()[:12]}


def cache_path(root: Path, meta: dict, n_samples: int, steps: int, seed: int, generator: dict | None = None,
               folder: str = "demos") -> Path:
    """Where the scripted demonstrations of this task setting are cached (keyed by content:
    the task, L, T, the seed and :func:`generator_key`, so a changed demonstrator, env default
    or env code never reuses stale demos); ``folder``: another recording of the kind (the
    fixed evaluation sets, :mod:`dpnlab.eval_set`)."""
    key = json.dumps({"meta": meta, "n": n_samples, "steps": steps, "seed": seed, "generator": generator},
                     sort_keys=True, default=str)
    digest = hashlib.sha1(key.encode()).hexdigest()[:10]
    return root / folder / f"{meta['env_id'].split('/')[-1].lower()}-L{n_samples}-{digest}.npz"
