"""A Gymnasium environment over the in-process simulator (`common.sim.simulator.FleetSim`).

`EVFleetEnv(config, case=None, days=1)`:

- **Observation**: the state vector the learner sees, `Box` of float64, features
  `common.control.state.feature_names(case)`: `(t, n_min, n_max, T, Fr_ave, Fr_2, Fr_5, Fr_10)`, plus
  `(I1, I2)` in the PV case. Bounds, each one the features provably respect:

  - `t` ∈ [0, 1440): minute of the day (at most 1440 − δc).
  - `n_min`, `n_max` ∈ [0, N]: counts of EVs.
  - `T` ∈ [0, N·S·δs], S = ⌈capacity / (P·δs)⌉ whole steps from empty to full (21 with the
    defaults: 16.67 kWh at 0.8333 kWh a step, so 210 min, not 200).
  - `Fr_*` ∈ [1 − S, 1]: Fr = (t_a − t_r)/t_a with t_a ≥ δs (the state builder's floor) and
    0 ≤ t_r ≤ S·δs; the mean and percentiles stay inside.
  - `I1` ∈ [0, +inf): PV energy of the past hour; no finite bound is provable for every PV source
    (a TMY file can hold anything), so `check_env` warns about this one infinite bound.
  - `I2` ∈ [1, 3]: the weather class forecast.

- **Action**: `Discrete(N + 1)`, the number of EVs to charge. Only H_t = {n_min, …, n_max} of the
  current state is feasible. The feasible set is exposed as an action mask, in both conventions an
  agent may read: `info["action_mask"]` of `reset` and `step` (int8 of shape (N + 1,), 1 on H of
  the observation returned: Gymnasium's convention) and the method `action_masks()` (the same
  array for the current state: what sb3-contrib's `MaskablePPO` calls). An action outside H_t is
  **clipped** into it, never refused: `n_min` if below, `n_max` if above (the simulator must charge
  the critical EVs and cannot charge more than can charge). The clip is reported, not silent:
  `info` of `step` carries `n_min`, `n_max` (of the state the action was applied in), `requested`,
  `action` (the action applied) and `clipped` (whether they differ).
- **Reward**: the simulator's, per control step: the sum over its simulation steps of
  −(P_ref − P)² (cases load, ramp; kW²) or min(PV, P) (case pv; kW).
- **Episode**: `days` simulated days from the epoch, their control steps (72 a day
  with the defaults); `terminated` is always False, `truncated` is True at the last step. When a
  step closes a day, `info["day_summary"]` is its `DaySummary` as a dict.
- **Seeding**: `reset(seed=s)` simulates with `config.seed = s` (the fleet, its days and the
  weather all follow from it). `reset()` without a seed uses the config's own seed the first
  time, then a seed drawn from the environment's `np_random`, so a sequence of unseeded resets
  after a seeded one is reproducible and each episode is a new fleet and new days.
  `reset(options={"config_seed": s})` pins the config seed without reseeding `np_random`.

`info` of `reset` and `step` also carries `n_min` and `n_max` of the state returned (keys
`next_n_min`, `next_n_max` in `step`), the bounds behind its `action_mask`.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from common.control.state import feature_names
from common.model.config import MINUTES_PER_DAY, Case, Config
from common.sim.simulator import FleetSim, control_steps


def observation_bounds(config: Config, case: Case) -> tuple[np.ndarray, np.ndarray]:
    """The (low, high) of every state feature, as documented in the module docstring."""
    n = config.fleet.n_evs
    step = config.time.sim_step_min
    per_step = config.fleet.charge_power_kw * step / 60.0
    steps_to_full = max(1, math.ceil(config.fleet.battery_kwh / per_step - 1e-6))
    fr_low = 1.0 - steps_to_full
    low = [0.0, 0.0, 0.0, 0.0, fr_low, fr_low, fr_low, fr_low]
    high = [float(MINUTES_PER_DAY), n, n, float(n * steps_to_full * step), 1.0, 1.0, 1.0, 1.0]
    if case is Case.pv:
        low += [0.0, 1.0]
        high += [np.inf, 3.0]
    return np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)


class EVFleetEnv(gym.Env):
    """The EV-fleet charging problem of docs/design.md as a Gymnasium environment (see module doc)."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - Gymnasium's class attribute

    def __init__(self, config: Config | None = None, case: Case | str | None = None, days: int = 1) -> None:
        self.config = config if config is not None else Config()
        self.case = Case(case) if case is not None else self.config.case
        if days < 1:
            raise ValueError("days must be at least 1")
        self.days = int(days)
        self.features = feature_names(self.case)
        self.episode_steps = control_steps(self.config, self.days)
        n = self.config.fleet.n_evs
        low, high = observation_bounds(self.config, self.case)
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float64)
        self.action_space = spaces.Discrete(n + 1)
        self.sim: FleetSim | None = None
        self._decision = None
        self._t = 0
        self._seeded = False

    @property
    def decision(self):  # -> Decision | None
        """The simulator's decision behind the current observation (its feasible set, the observation, what greedy
        would do: `decision.greedy_action`); None before `reset`. Live: read it before the next `step`."""
        return self._decision

    def _obs(self) -> np.ndarray:
        return np.asarray(self._decision.select(self.features), dtype=np.float64)

    def action_masks(self) -> np.ndarray:
        """1 on the feasible actions H_t of the current state, 0 elsewhere (sb3-contrib's convention)."""
        if self._decision is None:
            raise RuntimeError("call reset() before action_masks()")
        mask = np.zeros(self.action_space.n, dtype=np.int8)
        mask[self._decision.n_min : self._decision.n_max + 1] = 1
        return mask

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options and options.get("config_seed") is not None:
            run_seed = int(options["config_seed"])
        elif seed is not None:
            run_seed = int(seed)
        elif not self._seeded:
            run_seed = self.config.seed
        else:
            run_seed = int(self.np_random.integers(0, 2**31 - 1))
        self._seeded = True
        cfg = self.config if run_seed == self.config.seed else self.config.with_overrides(seed=run_seed)
        self.run_config = cfg
        self.sim = FleetSim(cfg, self.case)
        self._decision = self.sim.reset()
        self._t = 0
        return self._obs(), {"n_min": self._decision.n_min, "n_max": self._decision.n_max, "seed": run_seed,
                             "action_mask": self.action_masks()}

    def step(self, action):
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        if self._t >= self.episode_steps:
            raise RuntimeError("the episode is over: call reset()")
        d = self._decision
        requested = int(action)
        applied = min(max(requested, d.n_min), d.n_max)
        self._decision, r, sim_info = self.sim.step(applied)
        self._t += 1
        truncated = self._t >= self.episode_steps
        info: dict[str, Any] = {
            "n_min": d.n_min, "n_max": d.n_max, "requested": requested, "action": applied,
            "clipped": applied != requested,
            "next_n_min": self._decision.n_min, "next_n_max": self._decision.n_max,
            "action_mask": self.action_masks(),
        }
        if "day_summary" in sim_info:
            info["day_summary"] = sim_info["day_summary"].as_dict()
        return self._obs(), float(r), False, truncated, info
