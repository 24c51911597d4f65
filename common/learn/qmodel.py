"""A trained Q-function on disk: plain arrays plus JSON in one `.npz`, loaded without pickle.

The file records the case, the state feature names, a hash of the configuration it was trained
on, the learner's parameters and the library versions, and a SHA-256 of its arrays, so that a
model for another case, other features, or a corrupt or tampered file is refused with one line.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

from common.learn.forest import ARRAY_NAMES, FlatForest, ForestFormatError
from common.model.config import Case, Config, ConfigError

FORMAT = "evfleet-q-model"
FORMAT_VERSION = 1


class ModelError(ConfigError):
    """A model file that cannot be used here; the message is one readable line."""


def _versions() -> dict[str, str]:
    out = {}
    for pkg in ("evfleet", "numpy", "scikit-learn"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


@dataclass
class QModel:
    forest: FlatForest
    case: Case
    features: tuple[str, ...]
    config_digest: str
    learner: dict
    trained_days: int
    versions: dict

    @classmethod
    def from_learner(cls, learner: object, config: Config, case: Case, features: tuple[str, ...],
                     trained_days: int) -> QModel:
        forest = learner.forest_  # type: ignore[attr-defined]
        if forest is None:
            raise ValueError("the learner is not fitted")
        # Copy: the learner refits its own forest in place tomorrow; a snapshot must not move.
        frozen = FlatForest(**{k: v.copy() for k, v in forest.arrays().items()}, n_features=forest.n_features)
        return cls(frozen, case, tuple(features), config.digest(), learner.get_params(),  # type: ignore[attr-defined]
                   trained_days, _versions())

    def meta(self) -> dict:
        return {
            "format": FORMAT, "format_version": FORMAT_VERSION, "case": self.case.value,
            "features": list(self.features), "n_features": self.forest.n_features,
            "config_digest": self.config_digest, "learner": self.learner, "trained_days": self.trained_days,
            "versions": self.versions, "arrays_sha256": self.forest.digest(),
        }

    def save(self, path: Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with tmp.open("wb") as f:
            np.savez_compressed(f, meta=np.array(json.dumps(self.meta(), sort_keys=True)), **self.forest.arrays())
        tmp.replace(path)  # atomic: a reader never sees half a model

    @classmethod
    def load(cls, path: Path | str, case: Case | None = None, features: tuple[str, ...] | None = None) -> QModel:
        """Read a model; refuse one for another case or feature set, or one that was altered."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                keys = set(z.files)
                expected = {"meta", *ARRAY_NAMES}
                if keys != expected:
                    raise ModelError(f"{path}: not an evfleet model (arrays {sorted(keys)})")
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in ARRAY_NAMES}
        except ModelError:
            raise
        except FileNotFoundError:
            raise ModelError(f"model file {path} does not exist") from None
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
            raise ModelError(f"{path}: not a readable evfleet model ({type(exc).__name__}: {exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise ModelError(f"{path}: not an evfleet model")
        if meta.get("format_version") != FORMAT_VERSION:
            raise ModelError(f"{path}: model format version {meta.get('format_version')} is not {FORMAT_VERSION}")
        try:
            forest = FlatForest(**arrays, n_features=int(meta["n_features"]))
            model_case = Case(meta["case"])
            model_features = tuple(str(f) for f in meta["features"])
        except (ForestFormatError, KeyError, ValueError, TypeError) as exc:
            raise ModelError(f"{path}: corrupt model ({exc})") from None
        if forest.digest() != meta.get("arrays_sha256"):
            raise ModelError(f"{path}: the model's arrays do not match their recorded hash (corrupt or tampered)")
        if forest.n_features != len(model_features) + 1:
            raise ModelError(f"{path}: corrupt model (feature count does not match)")
        if case is not None and model_case is not case:
            raise ModelError(f"{path}: the model was trained for the {model_case.value} case, not {case.value}")
        if features is not None and tuple(features) != model_features:
            raise ModelError(f"{path}: the model's state features {list(model_features)} are not {list(features)}")
        return cls(forest, model_case, model_features, str(meta.get("config_digest", "")),
                   dict(meta.get("learner", {})), int(meta.get("trained_days", 0)), dict(meta.get("versions", {})))
