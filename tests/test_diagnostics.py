"""R-hat at its edges: draws that agree give 1, draws with no within-chain spread in
some split give infinity (never NaN, which a stop rule would read as mixed), with no
warning from ArviZ's division by zero; and ArviZ imported on a background thread."""

import math
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tactile_bb.inference.diagnostics import rhat


def test_agreeing_draws_give_one_and_flat_chains_infinity():
    assert rhat(np.full((3, 20), 4.0)) == 1.0
    assert rhat(np.array([[3.0] * 20, [4.0] * 20])) == math.inf


def test_half_chains_flat_at_their_own_values_give_infinity_without_a_warning():
    # Each chain flat in each half: the split chains have no spread (warnings are errors here).
    draws = np.array([[3.0] * 10 + [5.0] * 10, [5.0] * 10 + [3.0] * 10, [3.0] * 10 + [4.0] * 10])
    assert rhat(draws) == math.inf


def test_a_nan_from_arviz_is_read_as_not_mixed(monkeypatch):
    import arviz

    monkeypatch.setattr(arviz, "rhat", lambda dataset: {"x": np.array(np.nan)})
    assert rhat(np.random.default_rng(0).normal(size=(4, 50))) == math.inf


def test_mixed_chains_give_about_one():
    # 4 x 400 independent draws: over seeds 0-299 the split R-hat had mean 1.0007 and sd
    # 0.0013; 0.007 is 5 sd (a false failure about once in a million seeds; seed fixed).
    assert rhat(np.random.default_rng(0).normal(size=(4, 400))) == pytest.approx(1.0, abs=0.007)


def test_draws_must_be_chains_by_steps():
    with pytest.raises(ValueError, match="draws must have shape"):
        rhat(np.zeros(10))


def test_arviz_imported_once_on_a_background_thread():
    # A fresh interpreter: this one has ArviZ imported already.
    code = textwrap.dedent("""
        import sys, threading
        import tactile_bb.inference.diagnostics
        D = sys.modules["tactile_bb.inference.diagnostics"]
        assert "arviz" not in sys.modules
        D.import_arviz_in_background(); D.import_arviz_in_background()
        (thread,) = D._IMPORTING
        assert thread is not threading.main_thread() and thread.daemon
        thread.join()
        assert "arviz" in sys.modules
        print(D.rhat([[1.0, 2.0, 3.0, 4.0], [2.0, 1.0, 4.0, 3.0]]) > 0)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-1] == "True"
