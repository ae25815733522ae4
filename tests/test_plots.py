"""PNG figures: valid files, sensible shapes, atomic writes."""

from __future__ import annotations

import os

import matplotlib.image as mpimg
import numpy as np
import pytest
import torch

from mocorecon.errors import InputError
from mocorecon.io.plots import write_comparison_png, write_motion_plot

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def check_png(path) -> np.ndarray:
    assert path.read_bytes()[:8] == PNG_MAGIC
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    return img


def test_motion_plot_png(tmp_path):
    t = 100.0 + np.linspace(0.0, 60.0, 200)
    rot = np.stack([np.sin(t), 0.5 * np.cos(t), 0.1 * t - 10], axis=1)
    tra = np.stack([t * 0.01, -t * 0.02, np.zeros_like(t)], axis=1)
    out = write_motion_plot(tmp_path / "sub" / "motion.png", t, rot, tra, t_ref_s=100.0,
                            title="test motion")
    assert out == tmp_path / "sub" / "motion.png"
    img = check_png(out)
    assert img.shape[0] > 300 and img.shape[1] > 500
    assert sorted(os.listdir(tmp_path / "sub")) == ["motion.png"]


def test_motion_plot_draws_the_motion_before_a_refinement_dashed() -> None:
    """``before``: the same readouts' motion under the initial calibration, dashed, one legend
    entry; its shape must match."""
    from mocorecon.io.plots import motion_plot_figure

    t = np.linspace(0.0, 10.0, 80)
    rot = np.stack([np.sin(t), np.cos(t), t], axis=1)
    tra = 2 * rot
    fig = motion_plot_figure(t, rot, tra, t_ref_s=0.0, before=(rot + 1.0, tra - 1.0))
    for ax, want in zip(fig.axes, (rot + 1.0, tra - 1.0)):
        dashed = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--" and len(ln.get_xdata()) == len(t)]
        assert len(dashed) == 3
        np.testing.assert_allclose(np.stack([ln.get_ydata() for ln in dashed], 1), want)
        labels = [text.get_text() for text in ax.get_legend().get_texts()]
        assert labels.count("initial calibration (dashed)") == 1
    with pytest.raises(InputError, match="before"):
        motion_plot_figure(t, rot, tra, t_ref_s=0.0, before=(rot[:-1], tra))


def test_motion_plot_torch_single_sample_and_errors(tmp_path):
    out = write_motion_plot(tmp_path / "m.png", torch.tensor([0.0]), torch.zeros(1, 3),
                            torch.zeros(1, 3), t_ref_s=0.0)
    check_png(out)
    with pytest.raises(InputError, match="shape"):
        write_motion_plot(tmp_path / "b.png", np.arange(3.0), np.zeros((3, 2)),
                          np.zeros((3, 3)), t_ref_s=0.0)
    with pytest.raises(InputError, match="finite"):
        write_motion_plot(tmp_path / "b.png", [0.0, np.nan], np.zeros((2, 3)),
                          np.zeros((2, 3)), t_ref_s=0.0)
    assert not (tmp_path / "b.png").exists()


def _phantom(n=(24, 20, 16)) -> np.ndarray:
    x, y, z = np.meshgrid(*[np.linspace(-1, 1, k) for k in n], indexing="ij")
    return ((x / 0.8) ** 2 + (y / 0.6) ** 2 + (z / 0.7) ** 2 < 1).astype(np.float64)


def test_comparison_png_rows_and_columns(tmp_path):
    truth = _phantom()
    rng = np.random.default_rng(0)
    vols = {
        "truth": truth,
        "motion-free": truth + 0.05 * rng.standard_normal(truth.shape),
        "uncorrected": np.roll(truth, 3, axis=0).astype(np.complex64),
        "corrected": torch.from_numpy(truth * 0.98),
    }
    metrics = {"uncorrected": "NRMSE 0.412", "corrected": "NRMSE 0.021"}
    out = write_comparison_png(tmp_path / "cmp.png", vols, metrics=metrics,
                               voxel_size_mm=(1.0, 1.0, 2.0), title="demo")
    img = check_png(out)
    assert img.shape[0] > img.shape[1]  # 4 rows x 3 columns: taller than wide
    # something non-uniform was drawn
    assert img[..., :3].std() > 0.05


def test_comparison_png_2d_volumes(tmp_path):
    sl = _phantom((32, 28, 1))
    out = write_comparison_png(tmp_path / "c2.png", {"truth": sl, "corrected": sl[:, :, 0]})
    img = check_png(out)
    assert img.shape[0] > img.shape[1]  # 2 rows x 1 column
    # mixing 2D and 3D rows works (the 2D row shows its single slice)
    check_png(write_comparison_png(tmp_path / "mix.png", {"a": _phantom(), "b": sl}))


def test_comparison_png_errors(tmp_path):
    with pytest.raises(InputError):
        write_comparison_png(tmp_path / "e.png", {})
    with pytest.raises(InputError, match="'bad'"):
        write_comparison_png(tmp_path / "e.png", {"bad": np.zeros((2, 2, 2, 2))})
    with pytest.raises(InputError, match="unknown"):
        write_comparison_png(tmp_path / "e.png", {"a": _phantom()}, metrics={"b": "x"})
    assert not list(tmp_path.iterdir())


def test_comparison_png_zero_volume(tmp_path):
    check_png(write_comparison_png(tmp_path / "z.png", {"truth": np.zeros((4, 4, 4))}))
