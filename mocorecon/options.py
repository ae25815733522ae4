"""Every option with a fixed set of values, in one table.

The config validator (:mod:`mocorecon.pipeline.config`), the CLI (:mod:`mocorecon.cli.main`)
and the modules that act on the values all read them from here, so a new value is added in
one place.
"""

from __future__ import annotations

__all__ = [
    "BACKENDS", "CHOICES", "COIL_MAPS_FRAMES", "COIL_MAP_METHODS", "COIL_MODES", "DENSITY_COMPENSATIONS", "DEVICES",
    "KSPACE_SIGNS",
    "OUT_OF_RANGE", "PRECONDITIONERS", "REFINABLE", "TRACKING_FORMATS", "TRAJECTORY_UNITS",
]

#: NUFFT backends (``auto``: the fastest one installed for the device).
BACKENDS = ("auto", "finufft", "cufinufft", "torchkbnufft")
#: Torch devices (``auto``: CUDA when available).
DEVICES = ("auto", "cpu", "cuda")
#: Coil model of a moving object (:mod:`mocorecon.coils.motion_model`).
COIL_MODES = ("auto", "static", "dominant", "states")
#: Coil-map estimation (:mod:`mocorecon.coils.calibration`).
COIL_MAP_METHODS = ("auto", "espirit", "walsh")
#: Frame of user-supplied coil maps.
COIL_MAPS_FRAMES = ("scanner", "reference")
#: Fourier sign of the stored k-space (``auto``: conjugate Siemens data).
KSPACE_SIGNS = ("auto", "ismrmrd", "conjugate")
#: Tracking-log formats (``auto``: detected from the first lines).
TRACKING_FORMATS = ("auto", "csv", "matrices", "xpace")
#: Readouts outside the log's span.
OUT_OF_RANGE = ("error", "clamp")
#: Units of a stored non-Cartesian trajectory (``auto``: normalized when ``max |traj| <= 0.5``).
TRAJECTORY_UNITS = ("auto", "cycles_per_fov", "normalized")

#: Density compensation of non-Cartesian samples (``auto``: for radial trajectories the analytic
#: ramp times each spoke's share of directions, Pipe-Menon for other non-Cartesian ones, none for
#: Cartesian data; :mod:`mocorecon.kspace.density`).
DENSITY_COMPENSATIONS = ("auto", "none", "pipe_menon", "ramp")

#: CG preconditioner (:mod:`mocorecon.operators.preconditioner`).
PRECONDITIONERS = ("none", "circulant")

#: What the calibration refinement can estimate (``refine``; :mod:`mocorecon.refine`): the
#: parameters, and ``coil_maps`` (with at least one of them) for the model's maps jointly.
REFINABLE = ("clock_offset", "cross_calibration", "coil_maps")

#: Config key -> allowed values.
CHOICES: dict[str, tuple[str, ...]] = {
    "tracking_format": TRACKING_FORMATS,
    "out_of_range": OUT_OF_RANGE,
    "backend": BACKENDS,
    "device": DEVICES,
    "coil_mode": COIL_MODES,
    "coil_maps_method": COIL_MAP_METHODS,
    "coil_maps_frame": COIL_MAPS_FRAMES,
    "kspace_sign": KSPACE_SIGNS,
    "trajectory_units": TRAJECTORY_UNITS,
    "preconditioner": PRECONDITIONERS,
    "density_compensation": DENSITY_COMPENSATIONS,
}
