"""What a person sees: a rich progress display over iterations and episodes with the live
reward, and summary tables at the end of a run and of a sweep. The loop only calls the
:class:`RunProgress` hooks, so it never depends on rich."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

console = Console(stderr=False, highlight=False)


class RunProgress:
    """Two bars (iterations, episodes of the current iteration) with the last rewards.

    When stdout is not a terminal (CI, parallel sweep jobs) the bars are replaced by one plain
    line per iteration, so logs stay readable.
    """

    def __init__(self, iterations: int, episodes: int, title: str, live: bool | None = None):
        self.live = console.is_terminal if live is None else live
        self.iterations, self.episodes, self.title = iterations, episodes, title
        self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                                 console=console, disable=not self.live, transient=False)

    def __enter__(self) -> "RunProgress":
        self.progress.__enter__()
        self.it_task = self.progress.add_task(self.title, total=self.iterations, info="")
        self.ep_task = self.progress.add_task("episodes", total=self.episodes, info="")
        return self

    def __exit__(self, *exc) -> None:
        self.progress.__exit__(*exc)

    def start(self, done_iterations: int) -> None:
        self.progress.update(self.it_task, completed=done_iterations)

    def episode(self, index: int, avg_reward: float) -> None:
        self.progress.update(self.ep_task, completed=index + 1, info=f"reward/step {avg_reward:+.4f}")

    def iteration(self, index: int, samples: int, metrics: Mapping[str, float], label: str | None = None) -> None:
        """An iteration ended (``label``: which seed of a group)."""
        info = (f"samples {samples}  train {metrics.get('train/avg_reward', math.nan):+.4f}  "
                f"eval {metrics.get('eval/avg_reward', math.nan):+.4f}")
        self.progress.update(self.it_task, completed=index + 1, info=f"{label} {info}" if label else info)
        self.progress.reset(self.ep_task, total=self.episodes, info="")
        if not self.live:
            title = f"{self.title} {label}" if label else self.title
            console.print(f"{title} iteration {index + 1}/{self.iterations}  {info}  "
                          f"loss {metrics.get('loss', math.nan):.4g}  BE {metrics.get('bellman_error', math.nan):.4g}")


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def table(title: str, rows: Iterable[Mapping[str, object]], columns: list[str]) -> Table:
    t = Table(title=title, title_justify="left")
    for c in columns:
        t.add_column(c.split("/")[0] if "/" in c else c, overflow="fold")
    for r in rows:
        t.add_row(*(_fmt(r.get(c, "")) for c in columns))
    return t


def print_run_summary(summary: Mapping[str, object]) -> None:
    """One run: a key/value table (fits any terminal width)."""
    t = Table(title="run summary", title_justify="left", show_header=False)
    t.add_column("key", style="bold")
    t.add_column("value", overflow="fold")
    for k in ("status", "task", "algo", "eta", "seed", "samples", "train/avg_reward", "eval/avg_reward",
              "best eval", "minutes", "error"):
        if k in summary:
            t.add_row(k, _fmt(summary[k]))
    console.print(t)


def print_group_summary(rows: list[Mapping[str, object]]) -> None:
    """A group of seeds (``seeds=[...]``): one row per seed's run."""
    cols = ["seed", "status", "algo", "eta", "samples", "train/avg_reward", "eval/avg_reward", "minutes", "error"]
    console.print(table(f"group summary ({len(rows)} seeds)", rows, cols))


def print_sweep_summary(rows: list[Mapping[str, object]]) -> None:
    cols = ["job", "status", "algo", "eta", "seed", "train/avg_reward", "eval/avg_reward", "error"]
    console.print(table(f"sweep summary ({len(rows)} jobs)", rows, cols))
