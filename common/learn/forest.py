"""A tree ensemble as flat numpy arrays: fast to act with, refreshable, safe to persist.

scikit-learn grows the trees; `FlatForest` keeps their structure (feature, threshold, children)
and leaf values in one set of arrays over all nodes of all trees. That gives three things the
learner needs: prediction for a handful of rows without scikit-learn's per-call overhead; leaf
values that can be recomputed for new targets without regrowing the trees (exact for that
structure); and a model file of plain arrays that loads without pickle.
"""

from __future__ import annotations

import hashlib

import numpy as np

ARRAY_NAMES = ("feature", "threshold", "left", "right", "value", "roots")


class ForestFormatError(ValueError):
    """Arrays that do not describe a valid forest."""


class FlatForest:
    """All trees' nodes in one array; a node is a leaf where `feature < 0`."""

    def __init__(self, feature: np.ndarray, threshold: np.ndarray, left: np.ndarray, right: np.ndarray,
                 value: np.ndarray, roots: np.ndarray, n_features: int) -> None:
        self.feature = np.ascontiguousarray(feature, dtype=np.int32)
        self.threshold = np.ascontiguousarray(threshold, dtype=np.float64)
        self.left = np.ascontiguousarray(left, dtype=np.int64)
        self.right = np.ascontiguousarray(right, dtype=np.int64)
        self.value = np.ascontiguousarray(value, dtype=np.float64)
        self.roots = np.ascontiguousarray(roots, dtype=np.int64)
        self.n_features = int(n_features)
        self._validate()

    @classmethod
    def from_sklearn(cls, ensemble: object) -> FlatForest:
        feats, thr, left, right, val, roots = [], [], [], [], [], []
        offset = 0
        for est in ensemble.estimators_:  # type: ignore[attr-defined]
            t = est.tree_
            roots.append(offset)
            feats.append(t.feature)
            thr.append(t.threshold)
            left.append(np.where(t.children_left >= 0, t.children_left + offset, -1))
            right.append(np.where(t.children_right >= 0, t.children_right + offset, -1))
            val.append(t.value[:, 0, 0])
            offset += t.node_count
        return cls(np.concatenate(feats), np.concatenate(thr), np.concatenate(left), np.concatenate(right),
                   np.concatenate(val), np.asarray(roots), ensemble.n_features_in_)  # type: ignore[attr-defined]

    @property
    def n_trees(self) -> int:
        return int(self.roots.size)

    def _validate(self) -> None:
        n = self.feature.size
        if not (self.threshold.size == self.left.size == self.right.size == self.value.size == n):
            raise ForestFormatError("node arrays differ in length")
        if self.roots.size == 0 or self.roots.min() < 0 or self.roots.max() >= n:
            raise ForestFormatError("tree roots out of range")
        inner = self.feature >= 0
        if np.any(self.feature[inner] >= self.n_features):
            raise ForestFormatError("a split names a feature the model does not have")
        for child in (self.left[inner], self.right[inner]):
            if child.size and (child.min() < 0 or child.max() >= n):
                raise ForestFormatError("a child index is out of range")
        # Children must come after their parent (as scikit-learn builds them): no cycles.
        if np.any(self.left[inner] <= np.flatnonzero(inner)) or np.any(self.right[inner] <= np.flatnonzero(inner)):
            raise ForestFormatError("a child precedes its parent")
        if not np.all(np.isfinite(self.value[~inner])):
            raise ForestFormatError("a leaf value is not finite")

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Global leaf index of every row in every tree, shape (rows, trees)."""
        # Trees compare float32 features with float64 thresholds, as scikit-learn does.
        x = np.asarray(x, dtype=np.float32).astype(np.float64)
        return walk(x, self.roots, self.feature, self.threshold, self.left, self.right)

    def predict(self, x: np.ndarray) -> np.ndarray:
        return self.value[self.apply(x)].mean(axis=1)

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in ARRAY_NAMES}

    def digest(self) -> str:
        h = hashlib.sha256()
        for name in ARRAY_NAMES:
            a = getattr(self, name)
            h.update(name.encode())
            h.update(str(a.dtype).encode())
            h.update(np.ascontiguousarray(a).tobytes())
        h.update(str(self.n_features).encode())
        return h.hexdigest()


def walk(x: np.ndarray, roots: np.ndarray, feature: np.ndarray, threshold: np.ndarray, left: np.ndarray,
         right: np.ndarray, missing_left: np.ndarray | None = None) -> np.ndarray:
    """The leaf (global node index) every row of `x` reaches in every tree rooted at `roots`, shape (rows, trees):
    left where `x[feature] <= threshold`. A NaN goes where `missing_left` says (scikit-learn's gradient boosting
    learns it per split); without it, right (a comparison with NaN is false)."""
    rows = np.arange(x.shape[0])[:, None]
    node = np.broadcast_to(roots, (x.shape[0], roots.size)).copy()
    while True:
        f = feature[node]
        inner = f >= 0
        if not inner.any():
            return node
        v = x[rows, np.where(inner, f, 0)]
        go_left = v <= threshold[node]
        if missing_left is not None:
            go_left = np.where(np.isnan(v), missing_left[node], go_left)
        node = np.where(inner, np.where(go_left, left[node], right[node]), node)
