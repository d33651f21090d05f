"""Time this build against another commit in one run: this working tree and a temporary git worktree of
REV side by side, each case in a persistent worker process per build, the builds alternating
round by round (this machine's speed drifts by ±10 % over tens of seconds, and its neighbours come and
go: only interleaved rounds give a ratio worth printing).

    from against import Builds
    with Builds("845fcd8") as builds:               # {"new": this tree, "old": a worktree of 845fcd8}
        times = builds.interleaved([("forward", "deltaflow-av2-leaderboard", 5)], threads=2, rounds=9)

A worker imports ``deltaflow`` from its build's tree (PYTHONPATH first on sys.path, before the editable
install) and the case code from this folder (``step_cases.py``, written against the API both share).
"""
from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SETTLE_S = 0.3
REPO = HERE.parent


class Worker:
    """One process of one build: loads cases on demand, runs one when asked, answers with its time."""

    def __init__(self, tree: Path, threads: int):
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), str(HERE)]))
        self.proc = subprocess.Popen([sys.executable, str(HERE / "timing_worker.py"), str(threads)], cwd=str(HERE),
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        self.tree = tree
        hello = self._ask({"op": "where"})
        if Path(hello["deltaflow"]).resolve().parent.parent != tree.resolve():
            raise RuntimeError(f"worker of {tree} imported deltaflow from {hello['deltaflow']}")

    def _ask(self, msg: dict) -> dict:
        self.proc.stdin.write(json.dumps(msg) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"timing worker of {self.tree} died (see its stderr above)")
        return json.loads(line)

    def run(self, case) -> float:
        return self._ask({"op": "run", "case": list(case)})["seconds"]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            self.proc.wait(timeout=30)


class Builds:
    """``new`` (this tree) and ``old`` (a temporary worktree of ``rev``), removed again on exit."""

    def __init__(self, rev: str):
        self.rev = rev
        self.trees = {"new": REPO}
        self._tmp = None

    def __enter__(self):
        self._tmp = Path(tempfile.mkdtemp(prefix="deltaflow-against-"))
        old = self._tmp / "old"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(old), self.rev],
                       check=True, capture_output=True, text=True)
        self.trees["old"] = old
        self.sha = subprocess.run(["git", "-C", str(old), "rev-parse", "--short", "HEAD"], check=True,
                                  capture_output=True, text=True).stdout.strip()
        return self

    def __exit__(self, *exc):
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(self.trees["old"])],
                       capture_output=True)
        shutil.rmtree(self._tmp, ignore_errors=True)

    def interleaved(self, cases, threads: int, rounds: int, warmup: int = 2) -> dict:
        """{case: {build: [seconds per round]}}: every case on both builds each round, the builds'
        order alternating (old first in even rounds), after ``warmup`` untimed runs of each."""
        workers = {name: Worker(tree, threads) for name, tree in self.trees.items()}
        try:
            times = {tuple(c): {name: [] for name in workers} for c in cases}
            for case in cases:
                for w in workers.values():
                    for _ in range(warmup):
                        w.run(case)
            for r in range(rounds):
                order = ["old", "new"] if r % 2 == 0 else ["new", "old"]
                for case in cases:
                    for name in order:
                        # the other build's OpenMP threads spin for a while after its run: the thread
                        # policy of the next run would count them as another process's load
                        time.sleep(SETTLE_S)
                        times[tuple(case)][name].append(workers[name].run(case))
            return times
        finally:
            for w in workers.values():
                w.close()

    def peak_memory_mb(self, case, threads: int) -> dict:
        """Peak RSS of each build running ``case`` twice in a fresh process (its own peak)."""
        out = {}
        for name, tree in self.trees.items():
            env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), str(HERE)]))
            res = subprocess.run([sys.executable, str(HERE / "timing_worker.py"), str(threads), "--peak",
                                  json.dumps(list(case))], cwd=str(HERE), env=env, capture_output=True, text=True,
                                 check=True)
            out[name] = json.loads(res.stdout.strip().splitlines()[-1])
        return out


def ratio(times: dict) -> dict:
    """new/old from the best rounds (noise only adds time) and the median of the rounds' own ratios."""
    per_round = [n / o for n, o in zip(times["new"], times["old"])]
    return {"old_s": statistics.median(times["old"]), "new_s": statistics.median(times["new"]),
            "old_best_s": min(times["old"]), "new_best_s": min(times["new"]),
            "ratio_best": min(times["new"]) / min(times["old"]), "ratio_median": statistics.median(per_round),
            "ratio_range": [min(per_round), max(per_round)]}
