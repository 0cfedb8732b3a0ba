"""Sensitivity plots: PNG files are written."""

import numpy as np
import pytest

from baxter_jax.sensitivity import gradient_sensitivity, sobol_indices
from baxter_jax.sensitivity.analytic import ISHIGAMI_LOWER, ISHIGAMI_UPPER, ishigami
from baxter_jax.sensitivity.plots import plot_gradient_sensitivity, plot_sobol

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _is_png(path):
    data = path.read_bytes()
    return len(data) > 1000 and data.startswith(PNG_MAGIC)


def test_plot_sobol(tmp_path):
    res = sobol_indices(ishigami, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 256)
    out = plot_sobol(res, tmp_path / "sub" / "sobol.png", title="Ishigami")
    assert out == tmp_path / "sub" / "sobol.png" and _is_png(out)


def _fourteen_var_result():
    lo = np.concatenate([np.full(7, 0.009), np.full(7, 2.4)])
    hi = np.concatenate([np.full(7, 0.025), np.full(7, 4.1)])
    w = np.linspace(1.0, 2.0, 14)

    def vg(x):
        return x**2 @ w, 2 * x * w

    names = [f"B{i}" for i in range(1, 8)] + [f"C{i}" for i in range(1, 8)]
    scale = np.concatenate([np.full(7, 1e4), np.full(7, 1e2)])
    return gradient_sensitivity(vg, lo, hi, 128, names=names, scale=scale)


@pytest.mark.parametrize("kind", ["box", "bar"])
def test_plot_gradient_two_panels(tmp_path, kind):
    res = _fourteen_var_result()
    out = plot_gradient_sensitivity(
        res,
        tmp_path / f"grad_{kind}.png",
        panels=[range(7), range(7, 14)],
        panel_titles=["B", "C"],
        ylabels=["dE/dB_i (J per unit)", "dE/dC_i (J per unit)"],
        scaled=True,
        kind=kind,
    )
    assert _is_png(out)


def test_plot_gradient_errors(tmp_path):
    res = gradient_sensitivity(ishigami, ISHIGAMI_LOWER, ISHIGAMI_UPPER, 32, scalar=True)
    assert _is_png(plot_gradient_sensitivity(res, tmp_path / "one.png"))
    with pytest.raises(ValueError, match="scale"):
        plot_gradient_sensitivity(res, tmp_path / "x.png", scaled=True)
    with pytest.raises(ValueError, match="out of range"):
        plot_gradient_sensitivity(res, tmp_path / "x.png", panels=[[0, 5]])
    with pytest.raises(ValueError, match="ylabels"):
        plot_gradient_sensitivity(res, tmp_path / "x.png", panels=[[0], [1, 2]], ylabels=["a"])
    with pytest.raises(ValueError, match="kind"):
        plot_gradient_sensitivity(res, tmp_path / "x.png", kind="violin")
