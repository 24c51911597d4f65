"""The deep-RL baseline of the paper's §IV-D: a DQN (stable-baselines3) on `common.sim.env.EVFleetEnv`.

Optional: it needs the `drl` extra (`pip install 'evfleet[drl]'`: torch 2.13.0 CPU and
stable-baselines3). torch and stable-baselines3 are imported lazily, inside the functions that need
them; without them `require_drl()` raises `DRLUnavailableError`, naming the extra, and `available()` is
False, so `evfleet evaluate` / `reproduce` simply leave the DQN out.

Same problem as FQI:

- **Days and seeds**: one episode of `days` days from the epoch with `config.seed`, so the DQN
  sees exactly the fleet, trips and weather FQI trains on (`common.learn.training.train` runs one
  `FleetSim` over all its days; `EVFleetEnv(days=D).reset(seed=config.seed)` is the same run).
- **Observation**: the state vector divided by the env's documented upper bounds
  (`common.sim.env.observation_bounds`): t/1440, n/N, T/(N·S·δs), Fr unchanged (its bound is 1), and
  in the PV case I2/3 and I1 divided by the plant's kWp (I1's documented bound is +inf: the
  plant's kWp·1 h is the scale of an hour's PV energy, not a proven bound).
- **Action**: `Discrete(N + 1)`, the number of EVs; the env clips it into H_t.
- **Exploration**: the same schedule as FQI, ε_d = max(0.05, 1 − 0.025·d) per day, day 0 fully
  random; a random action is drawn **uniformly in H_t** (as FQI's is), not in 0…N (which the
  clip would pile onto n_min and n_max).
- **Reward**: the env's reward times a constant (1/(N·P)² for tracking, 1/(N·P) for PV) so that
  the network's targets are O(1); a positive constant does not change the optimal policy.
- **Learning**: like FQI's "refit after each day", the DQN takes `gradient_steps_per_day`
  gradient steps at the end of every simulated day (train_freq = one day of control steps) on
  its replay buffer (all experience so far). Network, learning rate etc.: `DQNSettings`.
- **Determinism**: CPU only, `set_random_seed(seed)`, one torch thread while training and
  `torch.use_deterministic_algorithms(True)`; the same seed gives the same weights.

**Persistence and safety**. A model is saved with SB3's own `save` (`dqn.zip`: the torch state
dicts plus a JSON "data" file in which SB3 cloudpickles some objects) and a sidecar `dqn.json`
(case, features, config digest, settings, normalisation, SHA-256 of the zip). SB3's `DQN.load`
would unpickle that "data" file — arbitrary code from a file a user hands us — so it is never
called. `load_dqn` rebuilds the network from the sidecar's plain JSON and reads only
`policy.pth` from the zip with `torch.load(..., weights_only=True)`. That makes a user-given path
(`evfleet evaluate --dqn PATH`) safe to load; the hash check refuses a zip that is not the one
the sidecar describes.
"""

from __future__ import annotations

import copy
import hashlib
import importlib.util
import io
import json
import pickle  # for UnpicklingError only: nothing here unpickles
import time
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from common.control.policy import Decision, Policy
from common.control.state import feature_names
from common.learn.fqi import epsilon
from common.model.config import Case, Config, ConfigError
from common.sim.env import EVFleetEnv, observation_bounds

EXTRA = "drl"
INSTALL_HINT = f"the DQN baseline needs the optional extra `{EXTRA}`: pip install -e '.[{EXTRA}]'"
FORMAT = "evfleet-dqn-model"
FORMAT_VERSION = 1


class DRLUnavailableError(ImportError):
    """torch or stable-baselines3 is not installed."""


class DQNModelError(ConfigError):
    """A DQN model file that cannot be used here; one readable line."""


def available() -> bool:
    """True when torch and stable-baselines3 can be imported."""
    return all(importlib.util.find_spec(m) is not None for m in ("torch", "stable_baselines3"))


def require_drl() -> None:
    """Raise `DRLUnavailableError` (naming the `drl` extra) unless torch and stable-baselines3 import."""
    try:
        import stable_baselines3  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        raise DRLUnavailableError(f"{INSTALL_HINT} ({exc})") from None


@dataclass(frozen=True)
class DQNSettings:
    """The DQN's hyperparameters (see the module doc for the fixed choices)."""

    net_arch: tuple[int, ...] = (128, 128)
    learning_rate: float = 5e-4
    batch_size: int = 128
    buffer_size: int = 200_000
    gradient_steps_per_day: int = 300
    target_update_days: float = 1.0  # hard target update every this many days of gradient steps
    gamma: float = 0.95
    max_grad_norm: float = 10.0

    def as_dict(self) -> dict:
        d = asdict(self)
        d["net_arch"] = list(self.net_arch)
        return d

    @classmethod
    def from_dict(cls, data: dict) -> DQNSettings:
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        if "net_arch" in known:
            known["net_arch"] = tuple(int(x) for x in known["net_arch"])
        return cls(**known)


def observation_scale(config: Config, case: Case) -> np.ndarray:
    """What each state feature is divided by (see the module doc)."""
    _, high = observation_bounds(config, case)
    scale = high.copy()
    if case is Case.pv:
        scale[-2] = max(config.pv.plant_size_kwp(config.fleet.n_evs), 1e-9)  # I1: kWh of an hour at kWp
    return scale


def reward_scale(config: Config, case: Case) -> float:
    full = config.fleet.n_evs * config.fleet.charge_power_kw
    return 1.0 / full if case is Case.pv else 1.0 / full**2


class FeasibleDiscrete(spaces.Discrete):
    """`Discrete(N + 1)` whose `sample()` is uniform in the current H_t of an env (exploration as FQI's)."""

    def __init__(self, n: int, bounds: Callable[[], tuple[int, int]], seed: int | None = None) -> None:
        super().__init__(n, seed=seed)
        self._bounds = bounds

    def sample(self, mask: Any = None, probability: Any = None) -> np.int64:
        if mask is not None or probability is not None:
            return super().sample(mask=mask, probability=probability)
        lo, hi = self._bounds()
        return np.int64(self.np_random.integers(lo, hi + 1))

    def __reduce__(self) -> tuple:
        # SB3's save pickles the action space; the sampler reaches into the live env (the PV source holds a
        # lock), and a saved model needs only the plain space it acts in.
        return (spaces.Discrete, (int(self.n),))


class DQNEnv(gym.Wrapper):
    """`EVFleetEnv` with the DQN's normalised observation, scaled reward and H_t-uniform sampling."""

    def __init__(self, env: EVFleetEnv) -> None:
        super().__init__(env)
        self.scale = observation_scale(env.config, env.case)
        low, high = observation_bounds(env.config, env.case)
        high = np.where(np.isfinite(high), high / self.scale, np.inf)
        self.observation_space = spaces.Box(low=(low / self.scale).astype(np.float32),
                                            high=high.astype(np.float32), dtype=np.float32)
        self._bounds = (0, 0)
        self.action_space = FeasibleDiscrete(env.action_space.n, lambda: self._bounds)
        self.r_scale = reward_scale(env.config, env.case)

    def _obs(self, obs: np.ndarray) -> np.ndarray:
        return (np.asarray(obs, dtype=np.float64) / self.scale).astype(np.float32)

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self._bounds = (info["n_min"], info["n_max"])
        return self._obs(obs), info

    def step(self, action: Any):
        obs, r, term, trunc, info = self.env.step(action)
        self._bounds = (info["next_n_min"], info["next_n_max"])
        info["raw_reward"] = r
        return self._obs(obs), float(r) * self.r_scale, term, trunc, info


@dataclass
class DQNDayLog:
    day: int
    epsilon: float
    reward: float
    pv_utilisation: float | None
    forced: int
    deadline_misses: int


@dataclass
class DQNModel:
    """A trained DQN: the SB3 model and what it was trained on."""

    sb3: Any  # stable_baselines3.DQN
    case: Case
    features: tuple[str, ...]
    config_digest: str
    settings: DQNSettings
    trained_days: int
    scale: np.ndarray

    def q_values(self, state: np.ndarray) -> np.ndarray:
        import torch

        obs = torch.as_tensor((np.asarray(state, dtype=np.float64) / self.scale).astype(np.float32)[None, :])
        with torch.no_grad():
            return self.sb3.q_net(obs)[0].numpy().astype(np.float64)

    def act(self, state: np.ndarray, n_min: int, n_max: int) -> int:
        """The greedy action over 0…N, clipped into [n_min, n_max] (as the env applies it in training)."""
        a = int(np.argmax(self.q_values(state)))
        return min(max(a, n_min), n_max)

    def policy(self) -> DQNPolicy:
        return DQNPolicy(self)

    def meta(self, zip_sha256: str) -> dict:
        return {"format": FORMAT, "format_version": FORMAT_VERSION, "case": self.case.value,
                "features": list(self.features), "config_digest": self.config_digest,
                "settings": self.settings.as_dict(), "trained_days": self.trained_days,
                "scale": [float(x) for x in self.scale], "n_actions": int(self.sb3.action_space.n),
                "zip_sha256": zip_sha256}

    def save(self, directory: Path) -> Path:
        """Write `dqn.zip` (SB3's `save`) and `dqn.json` into `directory`; return the zip's path."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        path = directory / "dqn.zip"
        self.sb3.save(path)
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        (directory / "dqn.json").write_text(json.dumps(self.meta(digest), indent=2, sort_keys=True) + "\n")
        return path


class DQNPolicy(Policy):
    """A trained DQN acting greedily inside the simulator (the evaluation adapter)."""

    name = "dqn"

    def __init__(self, model: DQNModel) -> None:
        self.model = model

    def reset(self, config: Config, case: Case) -> None:
        if Case(case) is not self.model.case:
            raise ValueError(f"the DQN was trained for the {self.model.case.value} case, not {Case(case).value}")

    def act(self, decision: Decision) -> int:
        return self.model.act(decision.select(self.model.features), decision.n_min, decision.n_max)


@dataclass
class DQNTrainResult:
    model: DQNModel
    log: list[DQNDayLog]
    snapshots: dict[int, DQNModel] = field(default_factory=dict)  # the DQN after day d's training
    seconds: float = 0.0


def _make_sb3(env: gym.Env, settings: DQNSettings, seed: int, steps_per_day: int, days: int):
    from stable_baselines3 import DQN

    return DQN(
        "MlpPolicy", env, learning_rate=settings.learning_rate, buffer_size=max(settings.buffer_size, 1),
        learning_starts=steps_per_day - 1,  # day 0 acts randomly; the first gradient steps end day 0
        batch_size=settings.batch_size, gamma=settings.gamma,
        train_freq=(steps_per_day, "step"), gradient_steps=settings.gradient_steps_per_day,
        target_update_interval=max(1, int(settings.target_update_days * steps_per_day)),
        exploration_fraction=0.5, exploration_initial_eps=1.0, exploration_final_eps=0.05,
        max_grad_norm=settings.max_grad_norm, policy_kwargs={"net_arch": list(settings.net_arch)},
        seed=seed, device="cpu", verbose=0,
    )


class _DayEpsilon:
    """SB3 exploration schedule giving FQI's ε_d for the day the current timestep is in."""

    def __init__(self, total_steps: int, steps_per_day: int) -> None:
        self.total, self.spd = total_steps, steps_per_day

    def __call__(self, progress_remaining: float) -> float:
        t = round((1.0 - progress_remaining) * self.total)
        return epsilon(t // self.spd)


def _snapshot(sb3: Any, env: gym.Env, settings: DQNSettings, seed: int, spd: int, days: int) -> Any:
    """A frozen copy of the SB3 model's network (the buffer is not copied)."""
    clone = _make_sb3(env, replace(settings, buffer_size=1), seed, spd, days)
    clone.policy.load_state_dict(copy.deepcopy(sb3.policy.state_dict()))
    return clone


def train_dqn(config: Config, case: Case, days: int, settings: DQNSettings | None = None,
              snapshot_days: tuple[int, ...] = (), on_day: Callable[[DQNDayLog], None] | None = None
              ) -> DQNTrainResult:
    """Train a DQN for `days` days of `case` from the epoch with `config.seed` (FQI's days)."""
    require_drl()
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.utils import set_random_seed

    if days < 1:
        raise ValueError("days must be at least 1")
    case = Case(case)
    settings = settings or DQNSettings()
    spd = config.time.controls_per_day
    total = days * spd
    seed = config.seed
    threads = torch.get_num_threads()
    det = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    t0 = time.perf_counter()
    try:
        set_random_seed(seed)
        env = DQNEnv(EVFleetEnv(config, case, days=days))
        sb3 = _make_sb3(env, settings, seed, spd, days)
        sb3.exploration_schedule = _DayEpsilon(total, spd)
        scale = observation_scale(config, case)
        features = feature_names(case)
        log: list[DQNDayLog] = []
        snapshots: dict[int, DQNModel] = {}

        def wrap(model: Any, trained: int) -> DQNModel:
            return DQNModel(model, case, features, config.digest(), settings, trained, scale)

        class Days(BaseCallback):
            def _on_rollout_start(self) -> None:
                # A rollout is one day; it starts after the previous day's gradient steps.
                done = self.num_timesteps // spd
                if done >= 1 and (done - 1) in snapshot_days:
                    snapshots[done - 1] = wrap(_snapshot(self.model, env, settings, seed, spd, days), done)

            def _on_step(self) -> bool:
                info = self.locals["infos"][0]
                s = info.get("day_summary")
                if s is not None:
                    entry = DQNDayLog(s["day"], epsilon(s["day"]), s["reward"], s["pv_utilisation"], s["forced"],
                                      s["deadline_misses"])
                    log.append(entry)
                    if on_day is not None:
                        on_day(entry)
                return True

        sb3.learn(total_timesteps=total, callback=Days())
        model = wrap(sb3, days)
        if days - 1 in snapshot_days:
            snapshots[days - 1] = wrap(_snapshot(sb3, env, settings, seed, spd, days), days)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(det)
    return DQNTrainResult(model, log, snapshots, time.perf_counter() - t0)


def load_dqn(path: Path | str, config: Config, case: Case | None = None) -> DQNModel:
    """Load a DQN saved by `DQNModel.save` from any path, safely (weights only; see the module doc).

    `path` is the `dqn.zip` or the directory holding it and `dqn.json`. `config` gives the fleet
    size the network's action space must match.
    """
    require_drl()
    import torch

    path = Path(path)
    zpath = path / "dqn.zip" if path.is_dir() else path
    jpath = zpath.with_name("dqn.json")
    if zpath.is_file() and not zipfile.is_zipfile(zpath):  # a text file, an empty one, a truncated zip
        raise DQNModelError(f"{zpath}: not an evfleet DQN model file (not a zip archive; give the dqn.zip that "
                            "evfleet saved, or its directory)")
    try:
        meta = json.loads(jpath.read_text(encoding="utf-8"))
        blob = zpath.read_bytes()
    except FileNotFoundError:
        if not zpath.exists():
            raise DQNModelError(f"DQN model file {zpath} does not exist (a DQN is a dqn.zip with its dqn.json "
                                "beside it)") from None
        raise DQNModelError(f"{zpath}: not usable without its description {jpath.name} beside it") from None
    except (OSError, ValueError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise DQNModelError(f"{jpath}: not a readable DQN model description ({reason})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise DQNModelError(f"{jpath}: not an evfleet DQN model (format {FORMAT} v{FORMAT_VERSION})")
    if hashlib.sha256(blob).hexdigest() != meta.get("zip_sha256"):
        raise DQNModelError(f"{zpath}: does not match the hash in {jpath.name} (corrupt, tampered or replaced)")
    model_case = Case(meta["case"])
    if case is not None and model_case is not Case(case):
        raise DQNModelError(f"{zpath}: the DQN was trained for the {model_case.value} case, not {Case(case).value}")
    n_actions = config.fleet.n_evs + 1
    if int(meta.get("n_actions", -1)) != n_actions:
        raise DQNModelError(f"{zpath}: the DQN has {meta.get('n_actions')} actions, this fleet needs {n_actions}")
    try:
        with zipfile.ZipFile(io.BytesIO(blob)) as z:
            state = torch.load(io.BytesIO(z.read("policy.pth")), map_location="cpu", weights_only=True)
    except (KeyError, zipfile.BadZipFile, RuntimeError, OSError, pickle.UnpicklingError) as exc:
        # UnpicklingError: the weights-only unpickler met something that is not a tensor (a planted call).
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise DQNModelError(f"{zpath}: cannot read the network weights ({type(exc).__name__}: {reason})") from None
    settings = DQNSettings.from_dict(dict(meta.get("settings", {})))
    env = DQNEnv(EVFleetEnv(config, model_case, days=1))
    sb3 = _make_sb3(env, replace(settings, buffer_size=1), 0, config.time.controls_per_day, 1)
    try:
        sb3.policy.load_state_dict(state)
    except (RuntimeError, TypeError) as exc:
        raise DQNModelError(f"{zpath}: the weights do not fit the described network ({' '.join(str(exc).split())})"
                            ) from None
    scale = np.asarray(meta["scale"], dtype=np.float64)
    return DQNModel(sb3, model_case, tuple(meta["features"]), str(meta.get("config_digest", "")), settings,
                    int(meta.get("trained_days", 0)), scale)
