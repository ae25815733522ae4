"""Scale (issue "Scale"): coil compression and the time-to-quality stopping rule.

Truths: the uncompressed reconstruction of the same data (compression is one linear map over
coils, so it must not change the image beyond the discarded energy), and a 100-iteration
reference for the stopping rule.
"""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from mocorecon.pipeline.run import reconstruct
from mocorecon.pipeline.validate import _config_dict, nrmse
from mocorecon.sim.simulate import simulate

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")
_MOD = {"motion": "moderate", "max_rotation_deg": 6.0, "max_translation_mm": 5.0}


@pytest.fixture(scope="module")
def many_coils(tmp_path_factory) -> object:
    return simulate(tmp_path_factory.mktemp("cc"), matrix=(24, 24, 20), fov_mm=(220.0, 220.0, 183.0), n_coils=16,
                    **_MOD)


def test_coil_compression_keeps_the_image(many_coils) -> None:
    """16 -> 6 virtual coils after whitening, with motion: NRMSE against the truth at most
    1.02x the uncompressed one; the sidecar records what was kept."""
    truth = np.asarray(nib.load(str(many_coils.truth)).dataobj)
    cfg = {**_config_dict(Path(many_coils.config)), "iterations": 20}
    full = reconstruct(cfg)
    comp = reconstruct({**cfg, "virtual_coils": 6})
    assert comp.stats["coil_compression"]["virtual_coils"] == 6
    assert comp.stats["coil_compression"]["physical_coils"] == 16
    assert 0.9 < comp.stats["coil_compression"]["energy_retained"] <= 1.0
    assert nrmse(comp.image.numpy(), truth) <= 1.02 * nrmse(full.image.numpy(), truth)
    frac = reconstruct({**cfg, "coil_compression": 0.99})
    cc = frac.stats["coil_compression"]
    assert cc["energy_retained"] >= 0.99 and cc["virtual_coils"] < 16
    assert "coil_compression" not in full.stats


def test_all_virtual_coils_is_the_identity_map(many_coils) -> None:
    """Keeping every virtual coil is a unitary map of the whitened coils: the same image (up
    to the global phase the maps' virtual-body-coil reference picks, and to voxels at the edge
    of ESPIRiT's eigenvalue crop, which float32 rounding can tip either way)."""
    cfg = {**_config_dict(Path(many_coils.static_config)), "iterations": 30, "image_tolerance": 0}
    a = reconstruct(cfg).image.abs()
    b = reconstruct({**cfg, "virtual_coils": 16}).image.abs()
    assert float((b - a).norm() / a.norm()) < 1e-2
    # more virtual coils than the data have: every coil kept, and said so
    with pytest.warns(UserWarning, match=r"virtual_coils 20 is more than the 16 coils"):
        c = reconstruct({**cfg, "virtual_coils": 20, "iterations": 2})
    assert c.stats["coil_compression"]["virtual_coils"] == 16
    assert any("virtual_coils 20" in w for w in c.stats["warnings"])


@pytest.mark.parametrize("kind", ["3d", "2d"])
def test_stopping_rule_is_within_one_percent_of_more_iterations(tmp_path: Path, kind: str) -> None:
    """The default stop (image within 1% of where more iterations would take it) against a
    100-iteration reference, on two small validation-like scenarios."""
    if kind == "3d":
        sim = simulate(tmp_path, matrix=(24, 24, 20), fov_mm=(220.0, 220.0, 183.0), n_coils=6, **_MOD)
    else:
        sim = simulate(tmp_path, dims=2, matrix=(48, 48, 3), fov_mm=(220.0, 220.0, 5.0), n_coils=6,
                       motion="inplane", max_rotation_deg=6.0, max_translation_mm=5.0)
    cfg = {**_config_dict(Path(sim.config)), "iterations": 100, "tolerance": 1e-12}
    ref = reconstruct({**cfg, "image_tolerance": 0})
    stop = reconstruct(cfg)  # default image_tolerance 0.01
    its = [s["iterations"] for s in stop.stats["solver"]]
    assert max(its) < 100
    a, b = ref.image.numpy(), stop.image.numpy()
    assert np.linalg.norm(b - a) / np.linalg.norm(a) <= 0.01
