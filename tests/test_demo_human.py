"""``dpnlab demo mode=human``: choices typed at a prompt become the recorded actions."""

from __future__ import annotations

import subprocess

import numpy as np
from conftest import cli_env, dpnlab_command


def test_human_demo_records_the_typed_actions(tmp_path):
    out = tmp_path / "human.npz"
    typed = ["3", "nonsense", "99", "7", "a 12", "0"]          # bad entries are asked again
    proc = subprocess.run([*dpnlab_command(), "demo", "task=reacher", "experiment=smoke", "mode=human",
                           "learn.demo_samples=4", f"out={out}"], input="\n".join(typed) + "\n",
                          cwd=tmp_path, env=cli_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "not understood: 'nonsense'" in proc.stdout and "not understood: '99'" in proc.stdout
    with np.load(out) as z:
        assert z["actions"].tolist() == [3, 7, 12, 0]
    assert (tmp_path / "runs" / "demo_view.png").is_file()


def test_human_demo_stopped_early_keeps_what_was_recorded(tmp_path):
    out = tmp_path / "partial.npz"
    proc = subprocess.run([*dpnlab_command(), "demo", "task=reacher", "experiment=smoke", "mode=human",
                           "learn.demo_samples=10", f"out={out}"], input="4\n2\n",   # then EOF
                          cwd=tmp_path, env=cli_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "keeping the 2 transitions" in proc.stdout
    with np.load(out) as z:
        assert z["actions"].tolist() == [4, 2]


def test_human_demo_with_no_input_writes_nothing(tmp_path):
    out = tmp_path / "none.npz"
    proc = subprocess.run([*dpnlab_command(), "demo", "task=reacher", "experiment=smoke", "mode=human",
                           f"out={out}"], input="", cwd=tmp_path, env=cli_env(), capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 2
    assert "before any transition" in proc.stderr
    assert not out.exists()
