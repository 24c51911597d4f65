"""evfleet against EV2Gym 2.0.0: simulated 10-minute steps per second, interleaved in one run (issue 26).

    python benchmarks/bench_vs_ev2gym.py [--stations 100 1000 10000] [--rounds 5] [--baseline DIR]
                                         [--venv DIR] [--no-ev2gym]

EV2Gym runs its packaged workplace configuration (`example_config_files/V2GProfitMax.yaml`, scenario
`workplace`) with 10-minute steps over one day (144 steps) and N charging stations, under its
`ChargeAsFastAsPossible` heuristic, in a venv of its own that this script makes on first use (`--venv`,
the packages pinned in `EV2GYM_PACKAGES`; ev2gym is no dependency of evfleet). When that venv cannot be
made, EV2Gym is skipped with one line and evfleet is timed alone. evfleet runs the in-process simulator
(`FleetSim`) with N EVs under greedy over the same 144 steps (72 control steps of two).

Each side times its steps only, not its construction or reset, over one day per round; every side is
warmed up by one untimed day first. The rounds interleave the sides (each round in another order), so
that a shared, noisy machine slows them alike; the table gives each side's median of `--rounds` and the
ratio of the medians, with the ratio of the last round in brackets. Compare ratios, not steps per second
across runs.

`--baseline DIR`: another evfleet source tree (say a `git worktree` of main) timed in the same rounds and
printed as its own table, with the speed-up of this tree over it.

Then `EVFleetEnv.step` (`common.sim.env`, the Gymnasium environment) against a plain `FleetSim.step`,
both greedy over the same day (the same actions, so the same trajectory): their steps per second and
the env's against EV2Gym's.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

HERE = Path(__file__).resolve().parent.parent
DAY_STEPS = 144  # one day of 10-minute steps
# What EV2Gym 2.0.0 needs beyond its declared requirements (its modules import them) and pkg_resources.
EV2GYM_PACKAGES = ("ev2gym==2.0.0", "pandapower==3.5.6", "numba==0.68.1", "multicopula==0.0.2", "psutil==7.2.2",
                   "setuptools==65.5.0")
DEFAULT_VENV = Path.home() / ".cache" / "evfleet" / f"ev2gym-2.0.0-py{sys.version_info.major}{sys.version_info.minor}"

# One request a line on stdin ({"n", "seed", "kind"}), one answer a line ({"steps", "s"}) on the original stdout:
# the libraries' own prints go to stderr.
EVFLEET_WORKER = textwrap.dedent("""
    import json, os, sys, time
    out = os.fdopen(os.dup(1), "w")
    sys.stdout = sys.stderr
    from common.control.registry import make_policy
    from common.model.config import Config
    from common.sim.env import EVFleetEnv
    from common.sim.simulator import FleetSim, control_steps

    def sim_day(n, seed):
        cfg = Config(seed=seed).with_fleet_size(n)
        sim = FleetSim(cfg)
        policy = make_policy("greedy")
        policy.reset(cfg, sim.case)
        d = sim.reset()
        steps = control_steps(cfg, 1)
        t0 = time.perf_counter()
        for _ in range(steps):
            d, _, _ = sim.step(policy.act(d))
        return steps * cfg.time.steps_per_control, time.perf_counter() - t0

    def env_day(n, seed):
        cfg = Config(seed=seed).with_fleet_size(n)
        env = EVFleetEnv(cfg, days=1)
        env.reset()
        decision = lambda: env.decision if hasattr(env, "decision") else env._decision  # a tree without it
        steps, done = 0, False
        t0 = time.perf_counter()
        while not done:
            _, _, terminated, truncated, _ = env.step(decision().greedy_action)
            steps += 1
            done = terminated or truncated
        return steps * cfg.time.steps_per_control, time.perf_counter() - t0

    for line in sys.stdin:
        req = json.loads(line)
        steps, s = (sim_day if req["kind"] == "sim" else env_day)(req["n"], req["seed"])
        out.write(json.dumps({"steps": steps, "s": s}) + "\\n")
        out.flush()
""")

EV2GYM_WORKER = textwrap.dedent("""
    import json, os, sys, tempfile, time, warnings
    out = os.fdopen(os.dup(1), "w")
    sys.stdout = sys.stderr
    warnings.filterwarnings("ignore")
    import yaml
    import ev2gym
    from ev2gym.baselines.heuristics import ChargeAsFastAsPossible
    from ev2gym.models.ev2gym_env import EV2Gym

    pkg = os.path.dirname(ev2gym.__file__)
    with open(os.path.join(pkg, "example_config_files", "V2GProfitMax.yaml")) as f:
        base = yaml.safe_load(f)
    envs = {}
    tmp = tempfile.mkdtemp(prefix="ev2gym-bench-")
    for line in sys.stdin:
        req = json.loads(line)
        n = req["n"]
        env = envs.get(n)
        if env is None:
            cfg = dict(base, timescale=10, simulation_length=STEPS, number_of_charging_stations=n,
                       ev_specs_file=os.path.join(pkg, "data", os.path.basename(base["ev_specs_file"])))
            path = os.path.join(tmp, f"workplace-{n}.yaml")
            with open(path, "w") as f:
                yaml.safe_dump(cfg, f)
            env = envs[n] = EV2Gym(config_file=path, seed=req["seed"])
        env.reset(seed=req["seed"])
        agent = ChargeAsFastAsPossible()
        steps, done = 0, False
        t0 = time.perf_counter()
        while not done:
            _, _, terminated, truncated, _ = env.step(agent.get_action(env))
            steps += 1
            done = terminated or truncated
        out.write(json.dumps({"steps": steps, "s": time.perf_counter() - t0}) + "\\n")
        out.flush()
""").replace("STEPS", str(DAY_STEPS))


@dataclass
class Worker:
    """A side of the comparison in its own process, one day per request."""

    name: str
    proc: subprocess.Popen
    rates: dict[tuple[str, int], list[float]] = field(default_factory=dict)

    def day(self, kind: str, n: int, seed: int) -> float:
        """Steps per second of one day."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps({"kind": kind, "n": n, "seed": seed}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"{self.name}: the worker died (exit {self.proc.wait()}); run it alone to see why")
        got = json.loads(line)
        return got["steps"] / got["s"]

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def start(name: str, python: str, code: str, tree: Path | None, log: IO[str]) -> Worker:
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    proc = subprocess.Popen([python, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log,
                            text=True, env=env, cwd=str(tree) if tree is not None else None)
    return Worker(name, proc)


def ev2gym_python(venv: Path) -> tuple[str | None, str]:
    """The venv's python with EV2Gym installed (made on first use), or None and why not."""
    python = venv / "bin" / "python"
    stamp = venv / "evfleet-bench.txt"
    spec = " ".join(EV2GYM_PACKAGES)
    if python.exists() and stamp.exists() and stamp.read_text() == spec:
        return str(python), ""
    print(f"making EV2Gym's venv at {venv} ({spec}) …", file=sys.stderr, flush=True)
    steps = [[sys.executable, "-m", "venv", str(venv)],
             [str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", *EV2GYM_PACKAGES],
             [str(python), "-c", "import ev2gym.models.ev2gym_env, ev2gym.baselines.heuristics"]]
    for cmd in steps:
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
        except (OSError, subprocess.TimeoutExpired) as exc:
            return None, f"{' '.join(cmd[:3])}: {exc}"
        if done.returncode != 0:
            lines = [x for x in (done.stderr or done.stdout).splitlines() if x.strip() and "WARNING" not in x]
            return None, lines[-1].strip() if lines else f"{' '.join(cmd[:3])} exited {done.returncode}"
    stamp.write_text(spec)
    return str(python), ""


def fmt(x: float) -> str:
    return f"{x:,.0f}" if x >= 100 else f"{x:,.1f}"


def table(title: str, ours: Worker, ev2gym: Worker | None, stations: list[int]) -> None:
    print(f"\n{title}\n")
    if ev2gym is None:
        print("| stations | evfleet |\n| --- | --- |")
        for n in stations:
            print(f"| {n:,} | {fmt(statistics.median(ours.rates['sim', n]))} |")
        return
    print("| stations | evfleet | EV2Gym | ratio (last round) |\n| --- | --- | --- | --- |")
    for n in stations:
        a, b = ours.rates["sim", n], ev2gym.rates["sim", n]
        ratio, last = statistics.median(a) / statistics.median(b), a[-1] / b[-1]
        print(f"| {n:,} | {fmt(statistics.median(a))} | {fmt(statistics.median(b))} | {ratio:.1f}× ({last:.1f}×) |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stations", type=int, nargs="+", default=[100, 1000, 10_000])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--baseline", type=Path, default=None, help="another evfleet source tree, timed alongside")
    ap.add_argument("--venv", type=Path, default=DEFAULT_VENV, help="EV2Gym's own venv (made when missing)")
    ap.add_argument("--no-ev2gym", action="store_true", help="time evfleet only")
    ap.add_argument("--log", type=Path, default=None, help="where the workers' own output goes (default: nowhere)")
    args = ap.parse_args()
    if args.rounds < 1 or any(n < 1 for n in args.stations):
        ap.error("--rounds and --stations must be positive")
    if args.baseline is not None and not (args.baseline / "common" / "sim" / "simulator.py").is_file():
        ap.error(f"--baseline {args.baseline}: not an evfleet source tree")
    log = open(args.log, "w") if args.log else open(os.devnull, "w")  # noqa: SIM115 - closed below
    workers = [start("evfleet", sys.executable, EVFLEET_WORKER, HERE, log)]
    if args.baseline is not None:
        workers.append(start("baseline", sys.executable, EVFLEET_WORKER, args.baseline.resolve(), log))
    ev2gym = None
    if not args.no_ev2gym:
        python, why = ev2gym_python(args.venv)
        if python is None:
            print(f"EV2Gym: skipped (it could not be installed in its own venv {args.venv}: {why})")
        else:
            ev2gym = start("EV2Gym", python, EV2GYM_WORKER, None, log)
            workers.append(ev2gym)
    evfleets = [w for w in workers if w is not ev2gym]
    jobs = [(w, "sim") for w in workers] + [(w, "env") for w in evfleets]
    try:
        for n in args.stations:
            for w, kind in jobs:  # warm-up: imports, caches, EV2Gym's construction
                w.day(kind, n, 0)
            for r in range(args.rounds):
                turn = jobs[r % len(jobs):] + jobs[: r % len(jobs)]
                for w, kind in turn:
                    w.rates.setdefault((kind, n), []).append(w.day(kind, n, 1 + r))
            print(f"{n:,} stations: {args.rounds} rounds done", file=sys.stderr, flush=True)
    finally:
        for w in workers:
            w.close()
        log.close()

    what = f"simulated 10-minute steps per second, one day, medians of {args.rounds} (interleaved)"
    if args.baseline is not None:
        table(f"Baseline ({args.baseline}): {what}", evfleets[1], ev2gym, args.stations)
    table(f"This tree ({HERE}): {what}", evfleets[0], ev2gym, args.stations)
    if args.baseline is not None:
        print("\n| stations | speed-up over the baseline (last round) |\n| --- | --- |")
        for n in args.stations:
            a, b = evfleets[0].rates["sim", n], evfleets[1].rates["sim", n]
            print(f"| {n:,} | {statistics.median(a) / statistics.median(b):.2f}× ({a[-1] / b[-1]:.2f}×) |")

    print("\nEVFleetEnv.step against FleetSim.step (greedy, the same day): 10-minute steps per second\n")
    print("| tree | EVs | FleetSim.step | EVFleetEnv.step | env / plain | env / EV2Gym |")
    print("| --- | --- | --- | --- | --- | --- |")
    for w in evfleets:
        for n in args.stations:
            plain, env = statistics.median(w.rates["sim", n]), statistics.median(w.rates["env", n])
            vs = f"{env / statistics.median(ev2gym.rates['sim', n]):.1f}×" if ev2gym is not None else "—"
            print(f"| {w.name} | {n:,} | {fmt(plain)} | {fmt(env)} | {env / plain:.2f} | {vs} |")


if __name__ == "__main__":
    main()
