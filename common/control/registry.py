"""Policies by name, the table behind `--policy NAME`.

Entries are entry points (`"module:attribute"`), as Gymnasium's registry keeps them: the table
names its members without importing them, so a policy module (the baselines, the learner, the
MPC) depends on the policy interface and never on the registry, and importing the registry
loads nothing heavy. `register` adds one (a policy of your own) the same way.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from common.control.policy import Policy
from common.model.config import Case, Config

# Policies made from their name alone.
_BY_NAME: dict[str, str] = {
    "uncontrolled": "common.control.baselines:Uncontrolled",
    "latest": "common.control.baselines:Latest",
    "random": "common.control.baselines:RandomPolicy",
    "greedy": "common.control.baselines:MyopicGreedy",
    "mpc": "common.control.mpc:MPC",
}
# Policies loaded from a model file: `loader(path, config, case) -> Policy`.
_FROM_MODEL: dict[str, str] = {
    "fqi": "common.learn.fqi:load_policy",
}


def register(name: str, entry_point: str, from_model: bool = False) -> None:
    """Add a policy: `entry_point` is `"module:factory"` (`factory(**options)`, or with `from_model`
    `factory(path, config, case)`)."""
    if ":" not in entry_point:
        raise ValueError(f"entry point {entry_point!r} must be 'module:attribute'")
    (_FROM_MODEL if from_model else _BY_NAME)[name] = entry_point


def _load(entry_point: str):
    module, _, attr = entry_point.partition(":")
    return getattr(importlib.import_module(module), attr)


def policy_names() -> list[str]:
    return sorted([*_BY_NAME, *_FROM_MODEL])


def make_policy(name: str, **options: object) -> Policy:
    """A policy by name (`evfleet simulate --policy NAME`)."""
    if name in _FROM_MODEL:
        raise ValueError(f"policy {name} is loaded from a model file: use resolve_policy(..., model=PATH)")
    if name not in _BY_NAME:
        raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(policy_names())}")
    return _load(_BY_NAME[name])(**options)


def resolve_policy(name: str | None, config: Config, case: Case, model: Path | str | None = None) -> Policy:
    """The policy a command asked for: a baseline by name, or `fqi` from a model file.

    Raises ValueError (a baseline that does not exist, fqi without a model) or
    `common.learn.qmodel.ModelError` (a model that cannot be used for this case).
    """
    if model is not None and name not in (None, *_FROM_MODEL):
        raise ValueError(f"a model file is given, so the policy is fqi, not {name!r}")
    if model is not None or name in _FROM_MODEL:
        kind = name or "fqi"
        if model is None:
            raise ValueError(f"policy {kind} needs a model file (--model PATH)")
        return _load(_FROM_MODEL[kind])(model, config, case)
    return make_policy(name or "greedy")
