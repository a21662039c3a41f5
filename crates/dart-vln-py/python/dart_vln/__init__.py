"""dart_vln: R2R/REVERIE scoring, the DART test-time controls and the DART-VLN comparison.

The work is done by the Rust crates of the dart-vln workspace; this module only converts
between Python values (dicts, lists, NumPy arrays) and theirs. Errors are raised as
:class:`DartVlnError` with the message the ``dart-vln`` command line prints.

Data is read from ``data=`` when given, else ``$DART_VLN_DATA``, else ``../shared/data``.
"""

from __future__ import annotations

import json
import os
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Union

import numpy as np

from . import _native
from ._native import DartVlnError, FloydGraph

__all__ = [
    "DartVlnError",
    "FloydGraph",
    "SlotMemory",
    "VARIANTS",
    "anti_loop",
    "compare",
    "dart_config",
    "memory_weights",
    "paired_bootstrap",
    "score",
]

#: The variants ``compare`` runs by default, in its order.
VARIANTS: List[str] = list(_native.VARIANTS)

PathLike = Union[str, "os.PathLike[str]"]


def _path(p: Optional[PathLike]) -> Optional[str]:
    return None if p is None else os.fspath(p)


# --- scoring -------------------------------------------------------------------------------


def score(
    trajectories: Union[PathLike, Sequence[Mapping[str, Any]]],
    task: str = "r2r",
    split: str = "val_unseen",
    *,
    data: Optional[PathLike] = None,
    allow_partial: bool = False,
) -> Dict[str, Any]:
    """Score trajectories against a split, as ``dart-vln score`` does.

    ``trajectories`` is a trajectory file (DUET ``[[vp], …]`` or leaderboard
    ``[[vp, heading, elevation], …]`` paths; REVERIE entries carry ``predObjId``) or the same
    content as a list of dicts ``{"instr_id": …, "trajectory": […]}``.

    Returns ``{"summary": {...}, "episodes": [{...}, …]}``: the summary has the keys of
    ``dart-vln score --json`` (``episodes``, ``TL``, ``NE``, ``SR``, ``OSR``, ``SPL``,
    ``nDTW``, ``SDTW``, ``CLS``, ``RGS`` and ``RGSPL`` on REVERIE, ``backtrack_rate``,
    ``steps``; rates ×100), each episode row its per-episode metrics (``success``, ``spl``,
    ``nav_error``, ``trajectory_length``, … as 0/1 and metres).
    """
    if isinstance(trajectories, (str, os.PathLike)):
        out = _native.score_file(os.fspath(trajectories), task, split, _path(data), allow_partial)
    else:
        out = _native.score_json(
            json.dumps(list(trajectories)), task, split, _path(data), allow_partial
        )
    return json.loads(out)


def _rows(x: Union[Mapping[str, Any], Sequence[Mapping[str, Any]]]) -> str:
    if isinstance(x, Mapping):
        x = x["episodes"]
    return json.dumps(list(x))


def paired_bootstrap(
    base: Union[Mapping[str, Any], Sequence[Mapping[str, Any]]],
    variant: Union[Mapping[str, Any], Sequence[Mapping[str, Any]]],
    task: str = "r2r",
    *,
    resamples: int = 10_000,
    seed: int = 0,
) -> List[Dict[str, Any]]:
    """Paired bootstrap of ``variant − base`` over instructions, as ``compare`` reports it.

    ``base`` and ``variant`` are :func:`score` results (or their ``"episodes"`` lists) of the
    same episodes in the same order. Returns one dict per statistic (SR, SPL, TL, NE,
    backtrack_rate, and RGSPL on REVERIE): ``delta``, ``ci_low``, ``ci_high`` (95 %
    percentile interval) and ``significant`` (the interval excludes 0).
    """
    return json.loads(_native.paired_bootstrap(_rows(base), _rows(variant), task, resamples, seed))


# --- DART ----------------------------------------------------------------------------------


def dart_config(variant: str = "decay+anti-loop", **overrides: Any) -> Dict[str, Any]:
    """The full DART configuration of ``variant`` (one of :data:`VARIANTS`, or
    ``anti-loop``) with the paper's hyper-parameters, ``overrides`` applied and validated.

    Keys are the field names of the Rust ``DartConfig`` (``decay_lambda``, ``repeat_weight``,
    ``min_mem_weight``, ``max_mem_weight``, ``backtrack_penalty``, ``revisit_penalty``,
    ``revisit_thresh``, ``min_step``, the write-gate knobs, and the switches ``write_update``,
    ``read_decay``, ``anti_loop``); an unknown key raises :class:`DartVlnError`.
    """
    return json.loads(_native.dart_config(variant, json.dumps(overrides)))


def _config(config: Optional[Mapping[str, Any]]) -> str:
    return json.dumps(dict(config) if config is not None else dart_config())


def memory_weights(
    ages: Iterable[int],
    visit_counts: Iterable[int],
    novelty: Iterable[float],
    config: Optional[Mapping[str, Any]] = None,
) -> np.ndarray:
    """Read-side decay weights ``clip(exp(-λa)·max(1-α·c/(c+1), 0.1)·(0.5+0.5n), wmin, wmax)``
    of slots with ages ``a``, visit counts ``c`` (counted from 1: a new slot has been seen
    once, as upstream) and novelty EMAs ``n`` (float32 array)."""
    w = _native.memory_weights(
        [int(a) for a in ages],
        [int(c) for c in visit_counts],
        [float(n) for n in novelty],
        _config(config),
    )
    return np.asarray(w, dtype=np.float32)


class SlotMemory:
    """The per-episode slot memory with DART metadata (age, visit count, novelty EMA).

    With ``write_update`` off (baseline, decay-only, decay+anti-loop) every valid patch is
    appended; with it on (update-only, full-mode) a patch within ``match_radius`` of a slot is
    merged into it through the write gate. Stored content is never rewritten by decay: read
    :meth:`decay_weights` (or :meth:`read_log_priors`) at readout.
    """

    def __init__(self, dim: int, config: Optional[Mapping[str, Any]] = None) -> None:
        self._m = _native.SlotMemory(int(dim), _config(config))

    def observe(self, features: Any, positions: Any, valid: Any = None) -> Dict[str, int]:
        """Record one observation: ``features`` P × dim, ``positions`` P × 2 world xy,
        ``valid`` P flags (default all). Advances the memory step; returns
        ``{"step", "appended", "merged", "dropped"}``."""
        f = np.ascontiguousarray(features, dtype="<f4")
        if f.ndim != 2 or f.shape[1] != self._m.dim:
            raise DartVlnError(
                f"features: expected shape (P, {self._m.dim}), got {tuple(f.shape)}"
            )
        p = np.asarray(positions, dtype=np.float32).reshape(-1, 2)
        v = np.ones(f.shape[0], dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        out = self._m.observe(f.tobytes(), p.tolist(), v.tolist())
        return json.loads(out)

    def reset(self) -> None:
        """Start a new episode."""
        self._m.reset()

    def __len__(self) -> int:
        return len(self._m)

    @property
    def step(self) -> int:
        return self._m.step

    @property
    def features(self) -> np.ndarray:
        """Slot features, N × dim."""
        return np.asarray(self._m.features, dtype=np.float32).reshape(-1, self._m.dim)

    @property
    def positions(self) -> np.ndarray:
        return np.asarray(self._m.positions, dtype=np.float32).reshape(-1, 2)

    @property
    def ages(self) -> np.ndarray:
        return np.asarray(self._m.ages, dtype=np.int64)

    @property
    def visit_counts(self) -> np.ndarray:
        return np.asarray(self._m.visit_counts, dtype=np.int64)

    @property
    def novelty_ema(self) -> np.ndarray:
        return np.asarray(self._m.novelty_ema, dtype=np.float32)

    def decay_weights(self) -> np.ndarray:
        """Each slot's read weight (whether or not decay is on)."""
        return np.asarray(self._m.decay_weights(), dtype=np.float32)

    def read_log_priors(self) -> Optional[np.ndarray]:
        """``log`` of the decay weights to add to the intra-cell softmax logits, or ``None``
        when read decay is off."""
        p = self._m.read_log_priors()
        return None if p is None else np.asarray(p, dtype=np.float32)


def anti_loop(
    probs: Any,
    candidates: Sequence[Optional[str]],
    graph: Any,
    cur: str,
    prev: Optional[str] = None,
    visits: Optional[Mapping[str, int]] = None,
    *,
    t: int = 1,
    selectable: Optional[Sequence[bool]] = None,
    config: Optional[Mapping[str, Any]] = None,
) -> Dict[str, Any]:
    """Anti-loop regularisation of one decision.

    ``probs[j]`` is the probability of action j (0 = STOP, never penalised) and
    ``candidates[j]`` its viewpoint (``None`` for STOP or padding). ``graph`` is a
    :class:`FloydGraph` or any object whose ``path(a, b)`` returns the nodes after ``a`` up to
    and including ``b`` (``[]`` when ``a == b``, ``None`` when unreachable). ``cur`` is where
    the agent stands, ``prev`` the node it came through, ``visits`` decision-step visit counts,
    ``t`` the 0-based decision step. ``selectable`` defaults to the finite entries of
    ``probs``.

    Each selectable candidate whose first hop ``h`` is ``prev`` loses ``backtrack_penalty``,
    and one whose ``h`` was visited ≥ ``revisit_thresh`` times loses ``revisit_penalty``.
    Returns ``{"probs": ndarray, "action", "original_action", "applied", "triggered",
    "backtrack_hits", "revisit_hits"}``.
    """
    p = [float(x) for x in np.asarray(probs, dtype=np.float32).ravel()]
    out = json.loads(
        _native.anti_loop(
            p,
            list(candidates),
            graph,
            cur,
            prev,
            [(k, int(v)) for k, v in (visits or {}).items()],
            int(t),
            None if selectable is None else [bool(s) for s in selectable],
            _config(config),
        )
    )
    out["probs"] = np.asarray(out["probs"], dtype=np.float32)
    return out


# --- the main job --------------------------------------------------------------------------


def compare(
    task: str = "r2r",
    split: str = "val_unseen",
    *,
    variants: Optional[Sequence[str]] = None,
    out: Optional[PathLike] = None,
    limit: Optional[int] = None,
    shard: Optional[str] = None,
    model: Optional[PathLike] = None,
    features: Optional[str] = None,
    text_encoder: Optional[PathLike] = None,
    resamples: int = 10_000,
    seed: int = 0,
    data: Optional[PathLike] = None,
    progress: bool = False,
    **dart: Any,
) -> Dict[str, Any]:
    """Run ``dart-vln compare``: every variant on the split, scored, with paired-bootstrap
    deltas, written to ``out`` (default ``results/<task>-<split>``) and returned as data.

    Keyword arguments are the command's flags (``decay_lambda=0.2`` is
    ``--decay-lambda 0.2``; see ``dart-vln compare --help``). An interrupted run resumes from
    the journals in ``out``. Returns ``{"summary": dict (summary.json), "tables": str
    (tables.md), "out_dir": str, "per_episode": {variant: {metric: ndarray}}}``, where each
    variant's arrays are in split order and ``instr_id`` is a list.
    """
    flags: List[str] = ["--task", task, "--split", split]
    named: Dict[str, Any] = {
        "out": _path(out),
        "limit": limit,
        "shard": shard,
        "model": _path(model),
        "features": features,
        "text_encoder": _path(text_encoder),
        "resamples": resamples,
        "seed": seed,
        **dart,
    }
    if variants is not None:
        flags += ["--variants", ",".join(variants)]
    for k, v in named.items():
        if v is not None:
            flags += ["--" + k.replace("_", "-"), str(v)]
    r = json.loads(_native.compare(flags, _path(data), not progress))
    per: Dict[str, Dict[str, Any]] = {}
    for variant, rows in r["per_episode"].items():
        cols: Dict[str, Any] = {}
        for key in rows[0] if rows else []:
            vals = [row.get(key) for row in rows]
            cols[key] = vals if key in ("instr_id", "scan") else np.asarray(vals, dtype=float)
        per[variant] = cols
    r["per_episode"] = per
    return r
