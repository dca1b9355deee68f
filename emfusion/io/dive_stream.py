"""Records of a dive streamed in header-stamp order for online replay (``emfusion run``):
:class:`DiveIterator` reads the file once, sequentially, through the dive reader's decoding
(:mod:`emfusion.io.dive_reader`), holding only a reorder window and one batch; records one
at a time or as :class:`Group` s of consecutive records."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from emfusion.config import Topics
from emfusion.io.dive_reader import _CODE, Block, _Converter
from emfusion.io.messages import RosMcapReader
from emfusion.io.records import KINDS, REQUIRED, Record
from emfusion.io.stamps import StampReport

__all__ = ["DiveIterator", "Group", "iter_dive"]


@dataclass
class Group:
    """Consecutive records of a :class:`DiveIterator` (:meth:`DiveIterator.groups`), in
    order: stamps ``t`` (n,) int64 ns, kind codes ``code`` (n,) (indices into ``KINDS``),
    and where each row lives (``blocks[bid[i]]``, row ``row[i]``)."""

    t: np.ndarray
    code: np.ndarray
    bid: np.ndarray
    row: np.ndarray
    blocks: dict

    def __len__(self) -> int:
        return len(self.t)

    def kind(self, i: int) -> str:
        return KINDS[int(self.code[i])]

    def record(self, i: int) -> Record:
        """Record i (as the iterator yields it)."""
        return self.blocks[int(self.bid[i])].record(int(self.row[i]))

    def column(self, pos: np.ndarray, name: str) -> np.ndarray:
        """Column ``name`` (e.g. "gyro") of the records at positions ``pos`` (all of one
        array kind), (len(pos), ...) in their order."""
        b, r = self.bid[pos], self.row[pos]
        if len(b) and b[0] == b[-1] and (b == b[0]).all():
            return self.blocks[int(b[0])].cols[name][r]
        first = self.blocks[int(b[0])].cols[name]
        out = np.empty((len(pos),) + first.shape[1:], first.dtype)
        for k in np.unique(b).tolist():
            m = b == k
            out[m] = self.blocks[k].cols[name][r[m]]
        return out


class DiveIterator:
    """Records of a dive in global header-stamp order, for online replay.

    Iterating yields ``(kind, record)`` with kind in ``KINDS``. The file is read once,
    sequentially, never further than one batch (an MCAP chunk) ahead; a reorder buffer of
    ``reorder_window_ns`` of stamps absorbs messages whose file (log-time) order differs
    from their header-stamp order, as in foreign recordings where stamps lag reception. A
    message older than one already yielded (later than the window) and duplicate stamps
    on a topic are dropped; all problems are appended to ``skipped`` and passed to
    ``on_skip``. For well-formed files the records equal those of :func:`read_dive`.
    After iteration ``stamps`` holds the stamp reports (as ``Dive.stamps``).
    """

    def __init__(self, path: str | Path, topics: Topics | None = None,
                 on_skip: Callable[[str], None] | None = None,
                 reorder_window_ns: int = 1_000_000_000, progress: bool = False) -> None:
        self._conv = _Converter(path, topics or Topics(), on_skip, progress)
        self.path = self._conv.path
        self.skipped = self._conv.reader.issues
        self.window_ns = int(reorder_window_ns)
        self.stamps: dict[str, StampReport] = {}
        if isinstance(self._conv.reader, RosMcapReader):
            _check_summary(self._conv)

    def __iter__(self) -> Iterator[tuple[str, Record]]:
        return self._run(groups=False)

    def groups(self) -> Iterator[Group]:
        """The same records, as :class:`Group` s of consecutive records (in the same order,
        with the same drops and reports): one per emitted batch, without a record object
        per sample. Iterate either this or the iterator itself, once."""
        return self._run(groups=True)

    def _run(self, groups: bool):
        conv = self._conv
        w = self.window_ns
        blocks: dict[int, Block] = {}
        # pending records: stamp, file order, block id, row
        pend = [np.zeros(0, np.int64) for _ in range(4)]
        last: dict[str, Record] = {}
        state = {"emitted": -(2**63), "newest": -(2**63)}
        for n, chunk in enumerate(conv.blocks()):
            ev = [np.concatenate(x) for x in zip(*[
                (b.t_ns, b.seq, np.full(len(b.t_ns), n * 8 + j), np.arange(len(b.t_ns)))
                for j, b in enumerate(chunk)], strict=True)]
            for j, b in enumerate(chunk):
                blocks[n * 8 + j] = b
            o = np.argsort(ev[1], kind="stable")  # file order
            ev = [x[o] for x in ev]
            t = ev[0]
            run_max = np.maximum.accumulate(np.concatenate([[state["newest"]], t]))[:-1]
            if np.all(t >= run_max - w):  # nothing too late: emit in (stamp, order) order
                pend = [np.concatenate([p, x]) for p, x in zip(pend, ev, strict=True)]
                state["newest"] = max(state["newest"], int(t.max()))
                ready = pend[0] <= state["newest"] - w
                yield from self._emit([p[ready] for p in pend], blocks, last, state, groups)
                pend = [p[~ready] for p in pend]
            else:
                pend = yield from self._one_by_one(pend, ev, blocks, last, state, groups)
            keep = set(pend[2].tolist())
            for k in [k for k in blocks if k not in keep]:
                del blocks[k]
        yield from self._emit(pend, blocks, last, state, groups)
        self.stamps = conv.stamp_reports()
        for kind in REQUIRED:
            if conv.counts[kind] == 0:
                raise conv.missing_error(kind)

    def _emit(self, ev: list[np.ndarray], blocks: dict, last: dict, state: dict,
              groups: bool = False):
        """Yield pending records ``ev`` sorted by (stamp, file order), dropping duplicates
        (``groups``: as one :class:`Group`)."""
        if groups:
            g = self._group(ev, blocks, last, state)
            if g is not None:
                yield g
            return
        o = np.lexsort((ev[1], ev[0]))
        for t, bid, row in zip(ev[0][o].tolist(), ev[2][o].tolist(), ev[3][o].tolist(),
                               strict=True):
            b = blocks[bid]
            rec = b.record(row)
            prev = last.get(b.kind)
            state["emitted"] = t
            if prev is not None and prev.t_ns == t:
                self._conv.duplicate(b.kind, rec, prev)
                continue
            last[b.kind] = rec
            yield b.kind, rec

    def _group(self, ev: list[np.ndarray], blocks: dict, last: dict, state: dict) -> Group | None:
        """:meth:`_emit`'s records as one Group: a record of a kind stamped as the previous
        one of that kind kept is a duplicate (reported, dropped), as there."""
        o = np.lexsort((ev[1], ev[0]))
        t, bid, row = ev[0][o], ev[2][o], ev[3][o]
        if not len(t):
            return None
        ub, inv = np.unique(bid, return_inverse=True)
        code = np.array([_CODE[blocks[b].kind] for b in ub.tolist()], np.int8)[inv]
        keep = np.ones(len(t), bool)
        for c in np.unique(code).tolist():
            kind = KINDS[c]
            pos = np.flatnonzero(code == c)
            tk = t[pos]
            prev = last.get(kind)
            before = np.concatenate(([prev.t_ns if prev is not None else -(2**63)], tk[:-1]))
            dup = np.flatnonzero(tk == before)
            for j in dup.tolist():  # (rare) reported against the last record kept
                i = int(pos[j])
                a = j - 1
                while a >= 0 and not keep[pos[a]]:
                    a -= 1
                kept = blocks[int(bid[pos[a]])].record(int(row[pos[a]])) if a >= 0 else prev
                self._conv.duplicate(kind, blocks[int(bid[i])].record(int(row[i])), kept)
                keep[i] = False
            good = pos[keep[pos]]
            if len(good):
                last[kind] = blocks[int(bid[good[-1]])].record(int(row[good[-1]]))
        state["emitted"] = int(t[-1])
        if not keep.all():
            t, code, bid, row = t[keep], code[keep], bid[keep], row[keep]
        return Group(t, code, bid, row, dict(blocks)) if len(t) else None

    def _one_by_one(self, pend: list, ev: list, blocks: dict, last: dict, state: dict,
                    groups: bool = False):
        """The reorder buffer record by record (a batch with records later than the window)."""
        import heapq

        conv, w = self._conv, self.window_ns
        heap = list(zip(*[p.tolist() for p in pend], strict=True))
        heapq.heapify(heap)
        for item in zip(*[x.tolist() for x in ev], strict=True):
            t, bid = item[0], item[2]
            if t < state["emitted"]:
                conv.reader.issue(f"topic {getattr(conv.topics, blocks[bid].kind)}, stamp {t} "
                                  f"ns: older than already replayed stamp {state['emitted']} ns "
                                  f"(beyond the {w} ns reorder window); dropped")
                continue
            heapq.heappush(heap, item)
            state["newest"] = max(state["newest"], t)
            while heap and heap[0][0] <= state["newest"] - w:
                one = heapq.heappop(heap)
                yield from self._emit([np.array([x]) for x in one], blocks, last, state, groups)
        return [np.array([h[k] for h in heap], np.int64) for k in range(4)]


def _check_summary(conv: _Converter) -> None:
    """Fail early when an intact MCAP file's summary shows a required topic is missing."""
    from mcap.reader import make_reader

    try:
        with open(conv.path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 no usable summary: the streaming pass reports damage
        return
    if summary is None:
        return
    present = {c.topic for c in summary.channels.values()}
    for kind in REQUIRED:
        if getattr(conv.topics, kind) not in present:
            conv.reader.channels.update({c.topic: summary.schemas[c.schema_id].name
                                         if c.schema_id in summary.schemas else ""
                                         for c in summary.channels.values()})
            raise conv.missing_error(kind)


def iter_dive(path: str | Path, topics: Topics | None = None,
              on_skip: Callable[[str], None] | None = None,
              reorder_window_ns: int = 1_000_000_000) -> DiveIterator:
    """Iterator of ``(kind, record)`` in header-stamp order; see :class:`DiveIterator`."""
    return DiveIterator(path, topics, on_skip, reorder_window_ns)
