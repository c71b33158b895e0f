"""A tf2-like transform buffer: static and dynamic links, lookups through the common ancestor.

Each link child -> parent stores T_parent_child. A dynamic link is interpolated between its two
neighbouring samples (linear translation, slerp rotation); a stamp outside its samples, or between
two samples further apart than `max_gap_ns`, fails the lookup instead of being guessed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shelfscan import geometry
from shelfscan.errors import InputError, LookupFailed, SkipReason

DEFAULT_MAX_GAP_NS = 500_000_000  # 0.5 s: wider gaps between tf samples are a dropout, not motion
MAX_TRANSLATION_M = 1e6  # a link longer than 1000 km is a corrupt message, not a robot
MIN_QUATERNION_NORM = 1e-6  # shorter quaternions are zero up to noise: no rotation can be read from them


class BadTransform(InputError):
    """A transform the buffer refuses (it never holds a non-finite or meaningless pose)."""

    reason = SkipReason.BAD_TF


def _clean(frame: str) -> str:
    return frame.lstrip("/")


@dataclass
class _Link:
    parent: str
    static: bool
    static_T: np.ndarray | None = None
    _stamps: list[int] = field(default_factory=list)
    _trans: list[np.ndarray] = field(default_factory=list)
    _quats: list[np.ndarray] = field(default_factory=list)
    _arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def add(self, stamp_ns: int, t: np.ndarray, q: np.ndarray) -> None:
        if self.static:
            self.static_T = geometry.from_quat(t, q)
            return
        self._stamps.append(int(stamp_ns))
        self._trans.append(t)
        self._quats.append(q)
        self._arrays = None

    def prune_before(self, stamp_ns: int) -> None:
        stamps, trans, quats = self.arrays()
        keep = max(int(np.searchsorted(stamps, stamp_ns)) - 1, 0)  # one sample before, to interpolate from
        if keep:
            self._stamps, self._trans, self._quats = self._stamps[keep:], self._trans[keep:], self._quats[keep:]
            self._arrays = (stamps[keep:], trans[keep:], quats[keep:])

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._arrays is None:
            stamps = np.asarray(self._stamps, dtype=np.int64)
            order = np.argsort(stamps, kind="stable")
            stamps = stamps[order]
            trans = np.asarray(self._trans)[order]
            quats = np.asarray(self._quats)[order]
            # A repeated stamp keeps the sample received last.
            keep = np.ones(len(stamps), bool)
            keep[:-1] = stamps[1:] != stamps[:-1]
            self._arrays = (stamps[keep], trans[keep], quats[keep])
            self._stamps, self._trans, self._quats = list(stamps[keep]), list(trans[keep]), list(quats[keep])
        return self._arrays

    def at(self, stamp_ns: int, child: str, max_gap_ns: int) -> np.ndarray:
        if self.static:
            return self.static_T
        stamps, trans, quats = self.arrays()
        if len(stamps) == 0 or stamp_ns < stamps[0] or stamp_ns > stamps[-1]:
            span = f"[{stamps[0] / 1e9:.3f}, {stamps[-1] / 1e9:.3f}] s" if len(stamps) else "no samples"
            # "after" may still arrive (live); "before" never will
            late = len(stamps) == 0 or stamp_ns > stamps[-1]
            raise LookupFailed(
                f"{self.parent} -> {child}: stamp {stamp_ns / 1e9:.3f} s outside the buffer {span}",
                reason=SkipReason.TF_AFTER_BUFFER if late else SkipReason.TF_BEFORE_BUFFER,
            )
        i = int(np.searchsorted(stamps, stamp_ns, side="left"))
        if stamps[i] == stamp_ns:
            return geometry.from_quat(trans[i], quats[i])
        t0, t1 = stamps[i - 1], stamps[i]
        if t1 - t0 > max_gap_ns:
            raise LookupFailed(
                f"{self.parent} -> {child}: gap of {(t1 - t0) / 1e9:.3f} s in tf around {stamp_ns / 1e9:.3f} s",
                reason=SkipReason.TF_GAP,
            )
        alpha = (stamp_ns - t0) / (t1 - t0)
        q = geometry.slerp(quats[i - 1], quats[i], alpha)
        return geometry.from_quat((1 - alpha) * trans[i - 1] + alpha * trans[i], q)


class TfBuffer:
    """Holds the tf tree; `lookup(target, source, stamp_ns)` returns T_target_source."""

    def __init__(self, *, max_gap_ns: int = DEFAULT_MAX_GAP_NS, cache_ns: int | None = None) -> None:
        """cache_ns: keep this much dynamic history (live use); None keeps everything (offline replay)."""
        self.max_gap_ns = int(max_gap_ns)
        self.cache_ns = cache_ns
        self._links: dict[str, _Link] = {}
        self._added = 0

    def clear(self, *, keep_static: bool = False) -> None:
        """Forget the history; a time jump keeps the static tree, which does not depend on time."""
        if keep_static:
            self._links = {child: link for child, link in self._links.items() if link.static}
        else:
            self._links.clear()

    @property
    def frames(self) -> set[str]:
        return set(self._links) | {link.parent for link in self._links.values()}

    def set_transform(
        self, parent: str, child: str, stamp_ns: int, T_parent_child: np.ndarray, *, static: bool
    ) -> None:
        t, q = geometry.to_quat(np.asarray(T_parent_child, dtype=np.float64))
        self.set_transform_quat(parent, child, stamp_ns, t, q, static=static)

    def set_transform_quat(
        self, parent: str, child: str, stamp_ns: int, translation, quat_xyzw, *, static: bool
    ) -> None:
        """set_transform from a translation and a quaternion (x, y, z, w), as tf messages carry them
        (the buffer keeps quaternions: no round trip through a matrix, ~0.15 s of a 146-image bag)."""
        parent, child = _clean(parent), _clean(child)
        q = np.asarray(quat_xyzw, dtype=np.float64)
        t = np.asarray(translation, dtype=np.float64)
        where = f"tf {parent} -> {child} at {int(stamp_ns) / 1e9:.3f} s"
        if not (np.isfinite(t).all() and np.abs(t).max() <= MAX_TRANSLATION_M):
            raise BadTransform(f"{where}: translation {t.tolist()} is not finite or beyond {MAX_TRANSLATION_M:g} m")
        largest = float(np.abs(q).max()) if np.isfinite(q).all() else float("nan")
        if not largest > MIN_QUATERNION_NORM:
            raise BadTransform(f"{where}: quaternion {q.tolist()} is not a rotation (zero, NaN or inf)")
        q = q / largest  # scaled first: the squares of a huge component would overflow
        q = q / float(np.sqrt(q @ q))
        link = self._links.get(child)
        if link is None or link.parent != parent or link.static != static:
            # A new or re-parented link starts a fresh history: old samples belong to another tree.
            link = self._links[child] = _Link(parent, static)
        link.add(stamp_ns, t, q)
        self._added += 1
        if self.cache_ns is not None and not static and self._added % 256 == 0:
            for other in self._links.values():
                if not other.static:
                    other.prune_before(int(stamp_ns) - self.cache_ns)

    def _chain_to_root(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self._links:
            parent = self._links[chain[-1]].parent
            if parent in chain:
                raise LookupFailed(f"tf tree has a loop through '{parent}'", reason=SkipReason.TF_LOOP)
            chain.append(parent)
        return chain

    def _compose_up(self, chain: list[str], stamp_ns: int) -> np.ndarray:
        """T_top_bottom for chain = [bottom, ..., top]."""
        T = np.eye(4)
        for child in chain[:-1]:
            T = self._links[child].at(stamp_ns, child, self.max_gap_ns) @ T
        return T

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        target, source = _clean(target), _clean(source)
        known = self.frames
        for name in (target, source):
            if name not in known:
                raise LookupFailed(f"frame '{name}' does not exist in the tf tree", reason=SkipReason.TF_UNKNOWN_FRAME)
        up_source = self._chain_to_root(source)
        up_target = self._chain_to_root(target)
        common = next((f for f in up_source if f in set(up_target)), None)
        if common is None:
            raise LookupFailed(
                f"frames '{target}' and '{source}' are not connected in the tf tree", reason=SkipReason.TF_DISCONNECTED
            )
        T_common_source = self._compose_up(up_source[: up_source.index(common) + 1], stamp_ns)
        T_common_target = self._compose_up(up_target[: up_target.index(common) + 1], stamp_ns)
        return geometry.inverse(T_common_target) @ T_common_source
