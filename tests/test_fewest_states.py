"""coil_mode auto's one-state rule (mocorecon.coils.motion_model.fewest_states).

Truth: a two-state model whose second maps are the first times (1 + d): the readout-weighted
relative RMS mismatch is then d * sqrt(n_1 / N) by hand. The mismatch is taken at the maps' own
resolution: their central Fourier coefficients (numpy's FFT, cropped, is the truth), so detail
finer than the calibration region does not count. End to end, a moving scan's sidecar reports
the mismatch, and one state is used only below the tolerance.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from mocorecon.coils.motion_model import CoilModel, central_coefficients, fewest_states, map_mismatch


def _two_states(d: float) -> CoilModel:
    g = torch.Generator().manual_seed(0)
    m0 = torch.randn(3, 6, 5, generator=g, dtype=torch.complex64)
    maps = torch.stack([m0 * (1 + d), m0])  # state 1 holds most readouts
    state = torch.tensor([0, 1, 1, 1])
    poses = torch.eye(4, dtype=torch.float64).expand(2, 4, 4).clone()
    poses[1, 0, 3] = 2.0
    return CoilModel(maps, state, "states", {"state_counts": [1, 3]}, poses)


def test_mismatch_by_hand_and_the_tolerance() -> None:
    model = _two_states(0.2)
    assert map_mismatch(model) == pytest.approx(0.2 * math.sqrt(1 / 4), rel=1e-5)
    kept = fewest_states(model, 0.09)
    assert kept.maps.shape[0] == 2 and kept.mode == "states" and kept.info["map_mismatch"] == pytest.approx(0.1)
    one = fewest_states(model, 0.11)
    assert one.maps.shape[0] == 1 and one.state is None and one.mode == "dominant"
    torch.testing.assert_close(one.maps[0], model.maps[1])  # the largest state's maps and pose
    assert one.poses is not None and float(one.poses[0, 0, 3]) == 2.0
    single = CoilModel(model.maps[:1], None, "static")
    assert map_mismatch(single) == 0.0 and fewest_states(single, 0.0).maps.shape[0] == 1


@pytest.mark.parametrize("shape,sizes", [((20, 9, 16), (6, 5, 24)), ((13, 8), (4, 7))])
def test_central_coefficients_are_the_cropped_fft(shape: tuple[int, ...], sizes: tuple[int, ...]) -> None:
    rng = np.random.default_rng(1)
    x = rng.standard_normal((2, 3, *shape)) + 1j * rng.standard_normal((2, 3, *shape))
    axes = tuple(range(-len(shape), 0))
    spec = np.fft.fftshift(np.fft.fftn(x, axes=axes), axes=axes)  # index n // 2 is frequency 0
    crop = (Ellipsis,) + tuple(slice(n // 2 - min(m, n) // 2, n // 2 - min(m, n) // 2 + min(m, n))
                               for n, m in zip(shape, sizes))
    got = central_coefficients(torch.as_tensor(x, dtype=torch.complex128), sizes).numpy()
    np.testing.assert_allclose(got, spec[crop], rtol=1e-10, atol=1e-9)


def test_detail_finer_than_the_calibration_does_not_count() -> None:
    """State 0 = smooth maps + a checkerboard (the grid's Nyquist frequency), state 1 = the
    smooth maps: nothing differs within the central 8 coefficients, so the mismatch is 0
    there, and the full-grid one (calibration_size = the grid) is the checkerboard's share."""
    n = 16
    z, y, x = torch.meshgrid(*(torch.arange(n, dtype=torch.float64),) * 3, indexing="ij")
    smooth = torch.stack([torch.exp(1j * 2 * math.pi * (x + c * y) / n) for c in range(2)])  # (2, n, n, n)
    checker = 0.3 * (-1.0) ** (x + y + z)
    maps = torch.stack([smooth + checker, smooth]).to(torch.complex128)
    model = CoilModel(maps, torch.tensor([0, 1, 1, 1]), "states", poses=None)
    assert map_mismatch(model, calibration_size=8) == pytest.approx(0.0, abs=1e-12)
    # full grid: ||checker|| per coil over ||smooth|| per coil (|smooth| = 1), weighted by 1/4
    assert map_mismatch(model, calibration_size=n) == pytest.approx(0.3 * math.sqrt(1 / 4), rel=1e-9)
    assert fewest_states(model, 0.01, calibration_size=8).maps.shape[0] == 1
    assert fewest_states(model, 0.01, calibration_size=n).maps.shape[0] == 2


def test_sidecar_reports_the_mismatch(tmp_path: Path) -> None:
    from mocorecon.pipeline.run import reconstruct
    from mocorecon.reconstruction import ReconOptions
    from mocorecon.sim.simulate import simulate

    sim = simulate(tmp_path / "d", matrix=(16, 16, 12), fov_mm=(220.0, 220.0, 165.0), n_coils=4,
                   motion="sudden", max_rotation_deg=12.0, max_translation_mm=8.0)
    cfg = yaml.safe_load(Path(sim.config).read_text())
    for key in ("kspace", "tracking", "cross_calibration"):
        cfg[key] = str(Path(sim.config).parent / cfg[key])
    cfg["iterations"] = 3
    side = {}
    for mode in ("auto", "states"):
        reconstruct({**cfg, "coil_mode": mode, "output": str(tmp_path / f"{mode}.nii.gz")}, write=True)
        side[mode] = json.loads((tmp_path / f"{mode}.json").read_text())
    eps = side["states"]["coil_map_mismatch"]
    assert side["states"]["coil_mode"] == "states" and side["states"]["motion_states"] > 1 and eps > 0
    assert side["auto"]["coil_map_mismatch"] == eps
    assert side["auto"]["coil_mode"] == ("dominant" if eps <= ReconOptions().state_map_tolerance else "states")
