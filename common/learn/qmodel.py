"""A trained Q-function on disk: plain arrays plus JSON in one `.npz`, loaded without pickle.

The file records the case, the state feature names, a hash of the configuration it was trained
on, the learner's parameters and the library versions, and a SHA-256 of its arrays, so that a
model for another case, other features, or a corrupt or tampered file is refused with one line.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

from common.control.beliefs import DRIVER_FEATURES
from common.control.state import all_feature_names
from common.learn.forest import ARRAY_NAMES, FlatForest, ForestFormatError
from common.learn.qfunction import QFunction, margin_for, post_columns
from common.model.config import Case, Config, ConfigError

FORMAT = "evfleet-q-model"
FORMAT_VERSION = 1


class ModelError(ConfigError):
    """A model file that cannot be used here; the message is one readable line."""


NOT_A_MODEL = "not an evfleet model file"


def _check_model_file(path: Path) -> None:
    """Refuse, with one line, what cannot be a model before numpy sees it: numpy's own errors for a
    text file talk about unpickling, which a model file never needs (and evfleet never does)."""
    if not path.exists():
        raise ModelError(f"model file {path} does not exist")
    if path.is_dir():
        raise ModelError(f"{path}: {NOT_A_MODEL} (a directory; give the model.npz that `evfleet train` wrote)")
    try:
        size = path.stat().st_size
        is_zip = zipfile.is_zipfile(path)
    except OSError as exc:
        raise ModelError(f"{path}: cannot read it ({exc.strerror or type(exc).__name__})") from None
    if size == 0:
        raise ModelError(f"{path}: {NOT_A_MODEL} (the file is empty)")
    if not is_zip:
        raise ModelError(f"{path}: {NOT_A_MODEL} (not an .npz archive; give the model.npz that `evfleet train` "
                         "wrote)")


def _why(exc: BaseException) -> str:
    """The reason numpy or zipfile gave, without numpy's advice to load pickled data."""
    text = " ".join(str(exc).split())
    if "pickle" in text.lower():
        return "it holds Python objects, which a model file never does"
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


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
        return cls(frozen, case, tuple(features), config.digest(), learner.model_params(),  # type: ignore[attr-defined]
                   trained_days, _versions())

    @property
    def reads_drivers(self) -> bool:
        """Whether the model reads the driver model's inputs: it needs a driver model to act (§9.7)."""
        return any(f in DRIVER_FEATURES for f in self.features)

    def q_function(self) -> QFunction:
        """The Q-function and how to read it (the learner's mode is in its recorded parameters)."""
        window = self.learner.get("action_window")
        return QFunction(self.forest, self.features, bool(self.learner.get("residual", False)),
                         bool(self.learner.get("relative_action", False)), None if window is None else int(window),
                         margin_for(self.learner.get("deviation_margin", 0.0), self.case),
                         bool(self.learner.get("post_decision")))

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
        _check_model_file(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                keys = set(z.files)
                expected = {"meta", *ARRAY_NAMES}
                if keys != expected:
                    raise ModelError(f"{path}: {NOT_A_MODEL} (it holds the arrays {sorted(keys)})")
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in ARRAY_NAMES}
        except ModelError:
            raise
        except OSError as exc:
            raise ModelError(f"{path}: cannot read it ({exc.strerror or type(exc).__name__})") from None
        except (ValueError, zipfile.BadZipFile, EOFError, KeyError, zlib.error) as exc:
            raise ModelError(f"{path}: not a readable evfleet model file ({_why(exc)})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise ModelError(f"{path}: {NOT_A_MODEL} (no evfleet metadata)")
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
        learner = dict(meta.get("learner", {}))
        post = len(post_columns(model_features)) + 1 if learner.get("post_decision") else 0
        if forest.n_features != len(model_features) + (2 if learner.get("relative_action") else 1) + post:
            raise ModelError(f"{path}: corrupt model (feature count does not match)")
        if case is not None and model_case is not case:
            raise ModelError(f"{path}: the model was trained for the {model_case.value} case, not {case.value}")
        unknown = [f for f in model_features if f not in all_feature_names(model_case) + DRIVER_FEATURES]
        if unknown:
            raise ModelError(f"{path}: the model reads state features {unknown} this evfleet does not compute")
        if features is not None and tuple(features) != model_features:
            raise ModelError(f"{path}: the model's state features {list(model_features)} are not {list(features)}")
        return cls(forest, model_case, model_features, str(meta.get("config_digest", "")),
                   dict(meta.get("learner", {})), int(meta.get("trained_days", 0)), dict(meta.get("versions", {})))
