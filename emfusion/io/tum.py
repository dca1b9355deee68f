"""TUM trajectory files: ``timestamp tx ty tz qx qy qz qw``, space separated (evo format).

Timestamps are written in seconds with exactly 9 decimals from the integer nanosecond
stamp (no float rounding); values with Python's shortest round-trip repr, so a write /
read round trip is exact. Lines that are empty or start with ``#`` are ignored on read.
"""

from __future__ import annotations

from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from emfusion.errors import DiveError

NS_PER_S = 1_000_000_000


def _format_stamp(t_ns: int) -> str:
    sign = "-" if t_ns < 0 else ""
    sec, ns = divmod(abs(int(t_ns)), NS_PER_S)
    return f"{sign}{sec}.{ns:09d}"


def write_tum(path: str | Path, t_ns: np.ndarray, position: np.ndarray,
              quat_xyzw: np.ndarray) -> None:
    """Write a trajectory; raises DiveError on mismatched shapes or non-finite values."""
    path = Path(path)
    t_ns = np.asarray(t_ns, dtype=np.int64).ravel()
    n = len(t_ns)
    position = np.asarray(position, dtype=np.float64)
    quat_xyzw = np.asarray(quat_xyzw, dtype=np.float64)
    if position.shape != (n, 3) or quat_xyzw.shape != (n, 4):
        raise DiveError(f"{path}: TUM needs t (N,), position (N,3), quat (N,4); got "
                        f"{t_ns.shape}, {position.shape}, {quat_xyzw.shape}")
    vals = np.hstack([position, quat_xyzw])
    bad = ~np.all(np.isfinite(vals), axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DiveError(f"{path}: non-finite pose at row {i} (stamp {int(t_ns[i])} ns); "
                        "filter invalid estimates before writing TUM")
    lines = [_format_stamp(t) + " " + " ".join(repr(v) for v in row)
             for t, row in zip(t_ns.tolist(), vals.tolist(), strict=True)]
    try:
        path.write_text("".join(line + "\n" for line in lines))
    except OSError as exc:
        raise DiveError(f"{path}: cannot write TUM file: {exc.strerror}") from exc


def _parse_stamp(text: str) -> int:
    d = Decimal(text)
    if not d.is_finite():
        raise InvalidOperation
    return int((d * NS_PER_S).to_integral_value())


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a TUM file -> (t_ns (N,) int64, position (N,3), quat_xyzw (N,4)).

    A line without exactly 8 numeric columns, or with a non-finite value, raises
    DiveError naming the file and line number.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DiveError(f"{path}: cannot read TUM file: {exc}") from exc
    ts: list[int] = []
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        cols = s.split()
        if len(cols) != 8:
            raise DiveError(f"{path}:{lineno}: expected 8 space-separated columns "
                            f"(timestamp tx ty tz qx qy qz qw), found {len(cols)}")
        try:
            t = _parse_stamp(cols[0])
            vals = [float(c) for c in cols[1:]]
        except (ValueError, InvalidOperation) as exc:
            raise DiveError(f"{path}:{lineno}: not a number in {s!r}") from exc
        if not all(np.isfinite(vals)):
            raise DiveError(f"{path}:{lineno}: non-finite value in {s!r}")
        ts.append(t)
        rows.append(vals)
    arr = np.array(rows, dtype=np.float64).reshape(-1, 7)
    return np.array(ts, dtype=np.int64), arr[:, :3].copy(), arr[:, 3:].copy()
