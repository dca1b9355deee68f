"""The library surface: the public names of ``emfusion``, the push/poll interface shared by
the online smoother and the EKF, and the runnable examples (examples/)."""

from __future__ import annotations

import importlib.util
import inspect
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import emfusion
from emfusion.estimator import OnlineEstimator

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_public_names_resolve():
    assert set(emfusion.__all__) == set(emfusion._EXPORTS) | {"__version__"}
    for name in emfusion.__all__:
        assert getattr(emfusion, name) is not None, name
    from emfusion import ErrorStateEKF, OnlineFilter, OnlineSmoother, load_config  # noqa: F401
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        emfusion.nothing  # noqa: B018


def test_import_is_lazy():
    """``import emfusion`` loads neither NumPy nor GTSAM (``emfusion --help`` stays fast)."""
    code = "import sys, emfusion; print(sorted({'numpy', 'gtsam'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(emfusion.__file__).parents[1])
    assert out.stdout.strip() == "[]"


def _interface(cls) -> dict[str, list[str]]:
    names = [n for n, v in vars(OnlineEstimator).items()
             if callable(v) and not n.startswith("_")]
    return {n: list(inspect.signature(getattr(cls, n)).parameters)[:3] for n in names}


def test_smoother_and_filter_share_the_push_poll_interface():
    cfg = emfusion.load_config()
    hs = emfusion.manual_handshake([0.5, 0.0, -0.4], 10**9, yaw=0.0)
    sm = emfusion.OnlineSmoother(cfg, hs)
    flt = emfusion.OnlineFilter(cfg, hs)
    assert isinstance(sm, OnlineEstimator) and isinstance(flt, OnlineEstimator)
    want = _interface(emfusion.OnlineSmoother)
    assert len(want) == 11
    assert _interface(emfusion.OnlineFilter) == want  # same names and leading parameters
    for est in (sm, flt):
        with pytest.raises(ValueError):
            est.push("sonar", None)
        e = est.poll()  # the smoother has the handshake's estimate, the filter none yet
        assert e is None or (e.t_ns == hs.t_ns and e.valid)


def _run_example(name: str, argv: list[str], capsys) -> str:
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(argv) == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("estimator", ["smoother", "filter"])
def test_online_example_runs(estimator, capsys):
    out = _run_example("online_push_poll", ["--estimator", estimator, "--duration", "8"], capsys)
    m = re.search(r"(\d+) polls: RMS error ([\d.]+) cm, median sigma ([\d.]+) cm", out)
    assert m, out
    n, rms, sigma = int(m[1]), float(m[2]), float(m[3])
    assert n >= 75  # 10 Hz over 8 s
    # a few cm on this dive (hold, then 0.1 m/s at 0.4-0.9 m), the reported sigma alike
    assert 0 < rms < 3.0 and 0 < sigma < 3.0 and np.isfinite(rms)


def test_batch_example_runs(capsys):
    out = _run_example("batch_smooth", ["--duration", "8"], capsys)
    m = re.search(r"batch RMS error ([\d.]+) cm, median sigma ([\d.]+) cm", out)
    assert m, out
    assert 0 < float(m[1]) < 2.0 and 0 < float(m[2]) < 2.0
    assert "fell back" not in out
