"""``dpnlab rollout`` and ``dpnlab gradcam`` (the paper's Figs. 4, 8, 10, 12) on a smoke checkpoint.

One smoke run (seconds) is trained per module; both commands run once through the real console
script, and what they wrote is checked against an independent replay of the episode in a fresh
env: the same greedy actions, the env's own rewards, the labels drawn from those rewards. Bad
input is checked in-process (fast): one ``dpnlab: error:`` line, exit 2, no file touched.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import error_lines, run_cli
from PIL import Image, ImageSequence

STEPS = 5   # learn.steps of experiment=smoke: the greedy episode's length


# ------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> SimpleNamespace:
    """A finished smoke run: its working dir, run dir, MLflow run id and store."""
    cwd = tmp_path_factory.mktemp("rollout")
    proc = run_cli(["train", "experiment=smoke", "threads=1"], cwd=cwd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (ckpt,) = [p for p in cwd.rglob("checkpoint.pt") if (p.parent / "job.json").is_file()]   # not the artifact
    job = json.loads((ckpt.parent / "job.json").read_text())
    return SimpleNamespace(cwd=cwd, run_dir=ckpt.parent, run_id=job["run_id"], uri=job["tracking_uri"])


@pytest.fixture(scope="module")
def rolled(trained) -> SimpleNamespace:
    """``dpnlab rollout run=<run id>`` (the id route: MLflow tag out_dir → checkpoint)."""
    proc = run_cli(["rollout", f"run={trained.run_id}", "threads=1"], cwd=trained.cwd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return SimpleNamespace(proc=proc, out=trained.run_dir / "rollout")


@pytest.fixture(scope="module")
def gradcammed(trained) -> SimpleNamespace:
    """``dpnlab gradcam run=<run dir>`` (the dir route), through :func:`dpnlab.cli.main` in this
    process: the same dispatch as the console script, without another ~5 s of imports."""
    import contextlib
    import io

    from dpnlab.cli import main
    out, err, old = io.StringIO(), io.StringIO(), os.getcwd()
    os.chdir(trained.cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(["gradcam", f"run={trained.run_dir}", "threads=1"])
    finally:
        os.chdir(old)
    assert code == 0, err.getvalue()[-3000:]
    return SimpleNamespace(proc=SimpleNamespace(stdout=out.getvalue(), stderr=err.getvalue()),
                           out=trained.run_dir / "rollout")


@pytest.fixture(scope="module")
def loaded(trained):
    """The checkpoint's config and agent, loaded in this process (chdir: the default store)."""
    from dpnlab.commands.rollout import build_agent, load_run
    old = os.getcwd()
    os.chdir(trained.cwd)
    try:
        run = load_run(str(trained.run_dir))
    finally:
        os.chdir(old)
    return SimpleNamespace(cfg=run.cfg, agent=build_agent(run.cfg, run.state))


def replay(cfg, reset_seed: int, actions: list[int]):
    """The episode again in a fresh env: observations before each action, renders, rewards."""
    from dpnlab.envs import make_env
    env = make_env(cfg, render_mode="rgb_array")
    obs, _ = env.reset(seed=reset_seed)
    observations, renders, rewards = [], [env.render()], []
    for a in actions:
        observations.append(obs)
        obs, r, *_ = env.step(a)
        rewards.append(float(r))
        renders.append(env.render())
    env.close()
    return observations, renders, rewards


# ------------------------------------------------------------------------------- rollout
def test_rollout_replays_the_greedy_episode_with_the_envs_rewards(trained, rolled, loaded):
    from dpnlab.envs import episode_seed
    record = json.loads((rolled.out / "rollout.json").read_text())
    assert record["run_id"] == trained.run_id
    assert not record["checkpoint"].startswith("/") and record["checkpoint"].endswith("checkpoint.pt")
    assert record["reset_seed"] == episode_seed(loaded.cfg.seed, 2, 0)   # the strip `train` logs
    assert len(record["actions"]) == len(record["rewards"]) == STEPS
    observations, _, rewards = replay(loaded.cfg, record["reset_seed"], record["actions"])
    np.testing.assert_allclose(record["rewards"], rewards, rtol=0, atol=1e-12)
    # the recorded actions are the checkpoint's greedy choices on those observations
    assert [loaded.agent.act(o, greedy=True) for o in observations] == record["actions"]
    for name in ("rollout_strip.png", "rollout.gif", "rollout.json"):
        assert str(rolled.out / name) in rolled.proc.stdout


def _tiles_of(strip: np.ndarray, n: int, th: int, tw: int) -> list[np.ndarray]:
    from dpnlab.pictures.strips import STRIP_GAP
    assert strip.shape[1] == n * tw + (n - 1) * STRIP_GAP and strip.shape[0] > th
    top = strip.shape[0] - th
    return [strip[top:, k * (tw + STRIP_GAP):k * (tw + STRIP_GAP) + tw] for k in range(n)]


def test_strip_shows_each_frame_with_its_env_reward(rolled, loaded):
    from dpnlab.pictures.strips import annotate, frame_label
    record = json.loads((rolled.out / "rollout.json").read_text())
    _, renders, rewards = replay(loaded.cfg, record["reset_seed"], record["actions"])
    tiles = [annotate(f, frame_label(k, rewards[k - 1] if k else None)) for k, f in enumerate(renders)]
    assert record["strip_frames"] == list(range(STEPS + 1))          # frames=12 > 6: all shown
    strip = np.asarray(Image.open(rolled.out / "rollout_strip.png").convert("RGB"))
    for k, (got, tile) in enumerate(zip(_tiles_of(strip, len(tiles), *tiles[0].shape[:2]), tiles)):
        np.testing.assert_array_equal(got, tile, err_msg=f"strip frame {k}")
        if k:   # the comparison sees the text: a wrong reward on the same picture does not match
            wrong = annotate(renders[k], frame_label(k, rewards[k - 1] + 0.5))
            assert not np.array_equal(got, wrong)


def test_the_strip_train_logs_is_its_greedy_episode_each_frame_labelled_with_its_step(trained, rolled, loaded):
    """``rollout.png`` of the finished run: the greedy episode ``dpnlab rollout`` replays (same
    reset seed), every frame labelled ``t=<step>``."""
    from dpnlab.pictures.strips import annotate
    record = json.loads((rolled.out / "rollout.json").read_text())
    _, renders, _ = replay(loaded.cfg, record["reset_seed"], record["actions"])
    tiles = [annotate(f, f"t={k}") for k, f in enumerate(renders)]
    strip = np.asarray(Image.open(trained.run_dir / "rollout.png").convert("RGB"))
    for k, got in enumerate(_tiles_of(strip, len(tiles), *tiles[0].shape[:2])):
        np.testing.assert_array_equal(got, tiles[k], err_msg=f"strip frame {k}")


def test_a_long_episode_strip_keeps_12_frames_spread_evenly_labelled_with_their_steps(tmp_path):
    from dpnlab.pictures.strips import annotate, save_strip
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (84, 84, 1), dtype=np.uint8) for _ in range(31)]   # the reacher: T=30
    strip = np.asarray(Image.open(save_strip(frames, tmp_path / "s.png", "title")).convert("RGB"))
    steps = [0, 3, 5, 8, 11, 14, 16, 19, 22, 25, 27, 30]        # round(linspace(0, 30, 12))
    tiles = [annotate(frames[k], f"t={k}") for k in steps]
    for got, step, tile in zip(_tiles_of(strip, 12, *tiles[0].shape[:2]), steps, tiles):
        np.testing.assert_array_equal(got, tile, err_msg=f"step {step}")
    assert not np.array_equal(tiles[1], annotate(frames[3], "t=1"))     # the label is the step, not the index


def test_gif_has_one_frame_per_step_each_labelled(rolled, loaded):
    from dpnlab.pictures.strips import annotate, frame_label
    record = json.loads((rolled.out / "rollout.json").read_text())
    _, renders, rewards = replay(loaded.cfg, record["reset_seed"], record["actions"])
    gif = Image.open(rolled.out / "rollout.gif")
    frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(gif)]
    assert len(frames) == STEPS + 1                 # the reset frame, then one per step
    band = frames[0].shape[0] - renders[0].shape[0]
    assert frames[0].shape[1] == renders[0].shape[1] and band > 0
    for k in range(1, len(frames)):
        assert not np.array_equal(frames[k], frames[k - 1]), f"GIF frames {k - 1} and {k} are the same"
    for k, f in enumerate(frames):
        # reacher's pictures and the label have few colours: the GIF palette keeps them exactly
        # (measured: 0.0), while the neighbour step's reward on the banner is >= 1.8 away
        right = annotate(renders[k], frame_label(k, rewards[k - 1] if k else None)).astype(int)
        diff = np.abs(f.astype(int) - right)
        assert diff[:band].mean() < 0.05, (k, "label", diff[:band].mean())
        assert diff[band:].mean() < 0.5, (k, "picture", diff[band:].mean())
    moved = any(a % 5 != 2 for a in record["actions"])   # reacher: action % 5 == 2 is Δ = 0
    if moved:
        assert not np.array_equal(frames[0][band:], frames[-1][band:]), "the arm moved but the pictures did not"


def test_artifacts_logged_and_run_status_unchanged(trained, rolled, gradcammed):
    from mlflow.tracking import MlflowClient
    client = MlflowClient(trained.uri)
    names = {a.path for a in client.list_artifacts(trained.run_id, "figures")}
    for name in ("rollout_strip.png", "rollout.gif", "rollout.json", "gradcam_grid.png", "gradcam.npz"):
        assert f"figures/{name}" in names, names
    steps = {a.path for a in client.list_artifacts(trained.run_id, "figures/gradcam")}
    assert steps == {f"figures/gradcam/gradcam_t{k:02d}.png" for k in range(STEPS)}
    assert client.get_run(trained.run_id).info.status == "FINISHED"


# ------------------------------------------------------------------------------- Grad-CAM
def test_gradcam_images_have_the_observations_size(gradcammed):
    for name in ("gradcam_grid.png", "gradcam.npz", "gradcam_t00.png"):
        assert name in gradcammed.proc.stdout
    data = np.load(gradcammed.out / "gradcam.npz")
    h, w = data["observations"].shape[1:3]
    assert data["maps"].shape == (STEPS, h, w)
    assert 0.0 <= data["maps"].min() and data["maps"].max() <= 1.0
    pngs = sorted((gradcammed.out / "gradcam").glob("gradcam_t*.png"))
    assert len(pngs) == STEPS
    for p in pngs:
        assert Image.open(p).size == (w, h) and Image.open(p).mode == "RGB"
    grid = Image.open(gradcammed.out / "gradcam_grid.png")
    assert grid.size[0] > w and grid.size[1] > h


def two_observations(cfg) -> list[np.ndarray]:
    """The start pose and the arm after ten large turns of joint 0 (action 0: Δ = −0.0875)."""
    from dpnlab.envs import make_env
    env = make_env(cfg)
    first, _ = env.reset(seed=0)
    obs = first
    for _ in range(10):
        obs, *_ = env.step(0)
    env.close()
    assert not np.array_equal(first, obs)
    return [first, obs]


def test_gradcam_content_depends_on_the_input_and_the_action(loaded):
    from dpnlab.pictures.gradcam import gradcam_maps
    net = loaded.agent.net
    a, b = two_observations(loaded.cfg)
    action = loaded.agent.act(a, greedy=True)
    maps = gradcam_maps(net, [a, b, a], [action] * 3, target="margin")
    assert maps.shape == (3, *a.shape[:2])
    assert maps[0].max() > 0 and maps[1].max() > 0, "blank heat maps: nothing to compare"
    assert np.abs(maps[0] - maps[1]).mean() > 1e-3, "two different observations gave the same heat map"
    np.testing.assert_allclose(maps[0], maps[2], atol=1e-6)          # same input, same map
    other = (action + 1) % loaded.agent.n_actions
    again = gradcam_maps(net, [a], [other], target="margin")
    assert np.abs(again[0] - maps[0]).mean() > 1e-4, "the heat map does not depend on the action"
    raw = gradcam_maps(net, [a, b], [action, action], target="action")   # the brief's target
    assert raw.shape == (2, *a.shape[:2]) and np.isfinite(raw).all()


def test_gradcam_imports_no_torchvision_leftover():
    """The stub that stands in for torchvision while pytorch_grad_cam imports is gone after."""
    import sys

    from dpnlab.pictures.gradcam import import_gradcam
    GradCAM, Target, show = import_gradcam()
    assert callable(GradCAM) and callable(Target) and callable(show)
    tv = sys.modules.get("torchvision")
    assert tv is None or getattr(tv, "__file__", None), "a torchvision stub leaked into sys.modules"


# ------------------------------------------------------------------------------- bad input
def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file()}


@pytest.mark.parametrize("command, args, needle", [
    ("rollout", ["run=no/such/dir"], "no/such/dir"),
    ("rollout", ["run=0123456789abcdef0123456789abcdef"], "0123456789abcdef0123456789abcdef"),
    ("rollout", ["run=RUN_DIR", "fps=3"], "fps"),
    ("rollout", ["run=RUN_DIR", "target=margin"], "target"),          # a gradcam key only
    ("rollout", ["run=RUN_DIR", "frames=0"], "frames"),
    ("rollout", ["seed=1"], "run"),
    ("rollout", ["run=CORRUPT"], "broken.pt"),
    ("rollout", ["run=RUN_DIR", "tracking.uri=sqlite:////nonexistent/mlflow.db"], "tracking.uri"),
    ("gradcam", ["run=RUN_DIR", "target=saliency"], "target"),
    ("gradcam", ["run=EMPTY_DIR"], "checkpoint.pt"),
])
def test_bad_input_is_one_line_exit_2_nothing_written(trained, tmp_path, monkeypatch, capsys, command, args, needle):
    from dpnlab.commands import rollout
    (tmp_path / "broken.pt").write_bytes(b"not a checkpoint at all")
    (tmp_path / "empty").mkdir()
    subst = {"RUN_DIR": str(trained.run_dir), "CORRUPT": str(tmp_path / "broken.pt"),
             "EMPTY_DIR": str(tmp_path / "empty")}
    args = [a.split("=", 1)[0] + "=" + subst.get(a.split("=", 1)[1], a.split("=", 1)[1]) for a in args]
    before, before_tmp = snapshot(trained.cwd), snapshot(tmp_path)
    monkeypatch.chdir(trained.cwd)
    capsys.readouterr()
    code = (rollout.main if command == "rollout" else rollout.gradcam_main)(args)
    err = capsys.readouterr()
    lines = error_lines(err.err)
    assert code == 2, (err.out, err.err)
    assert len(lines) == 1 and lines[0].startswith("dpnlab: error: "), err.err
    assert needle in lines[0], lines[0]
    assert snapshot(trained.cwd) == before and snapshot(tmp_path) == before_tmp


@pytest.mark.slow
def test_bad_run_through_the_console_script(trained):
    """The real process: no import warning or traceback beside the one line."""
    proc = run_cli(["gradcam", "run=nowhere"], cwd=trained.cwd)
    assert proc.returncode == 2, proc.stderr
    assert error_lines(proc.stderr) == ["dpnlab: error: run: no checkpoint at nowhere"]


# ------------------------------------------------------------------------------- Grad-CAM by hand
class _TinyNet:
    """conv 1→3 (3×3, padding 1: maps at the input's size, so no resize) → ReLU → linear → 4
    outputs; takes uint8 NHWC like the real nets and scales it itself."""

    @staticmethod
    def make():
        import torch
        from torch import nn

        class Tiny(nn.Module):
            def __init__(self):
                super().__init__()
                self.features = nn.Sequential(nn.Conv2d(1, 3, 3, padding=1), nn.ReLU(), nn.Flatten())
                self.out = nn.Linear(3 * 6 * 6, 4)

            def forward(self, obs):
                return self.out(self.features(obs.permute(0, 3, 1, 2).float() / 255.0))

        torch.manual_seed(0)
        net = Tiny()
        with torch.no_grad():
            net.features[0].bias.copy_(torch.tensor([-0.3, 0.1, -0.1]))   # some pre-activations < 0
        return net


def _hand_gradcam(net, obs, action: int, rectified: bool = True) -> np.ndarray:
    """Grad-CAM written out: A^k the feature maps (after the ReLU, or before it), y the action's
    output, α_k = mean over the map of ∂y/∂A^k, L = ReLU(Σ_k α_k A^k), scaled to [0, 1]
    (pytorch_grad_cam's min-max scaling, with its 1e-7)."""
    import torch
    x = torch.from_numpy(obs[None]).permute(0, 3, 1, 2).float() / 255.0
    z = net.features[0](x)
    a = torch.relu(z) if rectified else z
    a.retain_grad()
    y = net.out((torch.relu(a) if not rectified else a).flatten(1))[0, action]
    y.backward()
    alpha = a.grad[0].mean(dim=(1, 2))
    cam = torch.relu((alpha[:, None, None] * a[0]).sum(0)).detach().numpy()
    for _ in range(2):   # pytorch_grad_cam scales per layer, then the layers' mean again
        cam = cam - cam.min()
        cam = cam / (1e-7 + cam.max())
    return cam


def test_gradcam_map_is_the_hand_computed_one_on_the_rectified_maps():
    """Grad-CAM's A^k are the last conv layer's rectified maps: the map of a tiny net equals the
    one computed by hand from ReLU(conv(x)), and not the one from the pre-activations."""
    from dpnlab.pictures.gradcam import cam_layer, gradcam_maps
    net = _TinyNet.make()
    assert cam_layer(net) is net.features[1]
    obs = np.random.default_rng(0).integers(0, 256, size=(6, 6, 1), dtype=np.uint8)
    for action in range(4):
        want = _hand_gradcam(net, obs, action)
        pre = _hand_gradcam(net, obs, action, rectified=False)
        got = gradcam_maps(net, [obs], [action], target="action")[0]
        assert got.shape == (6, 6)
        np.testing.assert_allclose(got, want, atol=1e-5)
        if np.abs(pre - want).max() > 1e-3:   # the pre-ReLU map is another map (what was hooked before)
            assert np.abs(got - pre).max() > 1e-3
    differs = [np.abs(_hand_gradcam(net, obs, a) - _hand_gradcam(net, obs, a, rectified=False)).max() > 1e-3
               for a in range(4)]
    assert any(differs), "the tiny net does not tell rectified from pre-activation maps"


@pytest.mark.parametrize("command", ["rollout", "gradcam"])
def test_group_dir_names_its_seed_dirs(tmp_path, monkeypatch, capsys, command):
    """``run=<group dir>`` (a ``seeds=[...]`` job: group.json, seed<s>/ per seed) is one line
    naming the seed dirs it holds, exit 2, nothing written."""
    from dpnlab.commands import rollout
    group = tmp_path / "g"
    for s in (2, 10):
        (group / f"seed{s}").mkdir(parents=True)
    (group / "group.json").write_text(json.dumps({"group": "abc", "seeds": [2, 10], "dirs": ["seed2", "seed10"]}))
    before = snapshot(tmp_path)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    code = (rollout.main if command == "rollout" else rollout.gradcam_main)([f"run={group}"])
    lines = error_lines(capsys.readouterr().err)
    assert code == 2 and len(lines) == 1, lines
    assert lines[0].startswith("dpnlab: error: run: ") and "seed2/, seed10/" in lines[0], lines[0]
    assert f"run={group / 'seed2'}" in lines[0]
    assert snapshot(tmp_path) == before
