"""Non-uniform FFT operator over pluggable backends.

Semantics (identical on every backend, no scaling): for an image ``x`` on a grid of size
``N`` (fftshift convention: index ``N//2`` is the centre) and sample positions ``omega`` in
rad/voxel,

    forward:  y_j = sum_n x[n] exp(-i omega_j . (n - N//2))
    adjoint:  x[n] = sum_j y_j exp(+i omega_j . (n - N//2))

Backends: ``"finufft"`` (CPU, fast; the default where installed), ``"cufinufft"`` (CUDA, where
installed), ``"torchkbnufft"`` (pure PyTorch reference, any device). ``"auto"`` picks the
fastest one available for the device.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import math
import re
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..errors import ConfigError, InputError
from .base import LinearOperator

__all__ = ["NUFFT", "available_backends", "fast_options", "nufft_forward", "position_derivative_images",
           "resolve_backend", "side_by_side", "BACKENDS"]

from ..options import BACKENDS

#: The loosest tolerance :class:`_Plans` falls back to when finufft refuses the one asked for.
_EPS_CEILING = 1e-3
#: complex64 tolerances start at this times the norm of the grid's shape (see :class:`_Plans`).
_F32_FLOOR_PER_MODE = 5e-8
#: The lowest tolerance asked for at an upsampfac below 2.
_LOW_UPSAMPFAC_FLOOR = 2.1e-5


def _version_tuple(module: str) -> tuple[int, ...]:
    """Installed version of a distribution as integers (``(0,)`` when absent)."""
    try:
        text = importlib.metadata.version(module)
    except importlib.metadata.PackageNotFoundError:
        return (0,)
    return tuple(int(p) for p in re.findall(r"\d+", text)[:3])


#: finufft before 2.6 spreads a batch of type-1 transforms one per thread (deterministic) only
#: when asked (``spread_thread=2``); 2.6 deprecated the option (and warns when it is given).
_FINUFFT_SPREAD_THREAD = _version_tuple("finufft") < (2, 6)


def _has(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def available_backends(device: torch.device | str = "cpu") -> list[str]:
    """Backends usable on ``device``, fastest first."""
    dev = torch.device(device)
    out = []
    if dev.type == "cpu" and _has("finufft"):
        out.append("finufft")
    if dev.type == "cuda" and _has("cufinufft"):
        out.append("cufinufft")
    if _has("torchkbnufft"):
        out.append("torchkbnufft")
    return out


def resolve_backend(backend: str, device: torch.device | str = "cpu") -> str:
    """Turn ``"auto"`` into a concrete backend and check that the choice works on ``device``."""
    if backend not in BACKENDS:
        raise ConfigError(f"nufft backend {backend!r}: choose one of {', '.join(BACKENDS)}")
    avail = available_backends(device)
    if backend == "auto":
        if not avail:
            raise ConfigError("no NUFFT backend installed (need finufft or torchkbnufft)")
        return avail[0]
    if backend not in avail:
        raise ConfigError(f"nufft backend {backend!r} is not available on device "
                          f"{torch.device(device)} (available: {', '.join(avail) or 'none'})")
    return backend


def fast_options(dtype: torch.dtype) -> dict[str, Any]:
    """finufft settings for one-off transforms whose accuracy float32 bounds anyway (the
    Toeplitz kernel, the right-hand side ``E^H y``): in complex64, eps 3e-5 (the float32
    floor at this upsampling) with upsampfac 1.25, several times faster on large grids than
    the default (measured at 128^3 with 8 coils: the right-hand side 9.4 -> 5.6 s, 4e-5 from
    the eps 1e-6 result); in complex128 the defaults."""
    return {"eps": 3e-5, "upsampfac": 1.25} if dtype == torch.complex64 else {"eps": 1e-6, "upsampfac": None}


def _real_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.complex128 else torch.float32


def side_by_side(fn: Callable[[int], Any], count: int) -> list[Any]:
    """``[fn(0), ..., fn(count - 1)]``, run on up to ``torch.get_num_threads()`` threads at once
    (in order; one call at a time with one thread or one call). For finufft's single-threaded
    type-1 transforms (deterministic spreading): the parallelism comes from running several
    side by side (finufft releases the GIL)."""
    workers = min(count, torch.get_num_threads())
    if workers <= 1:
        return [fn(k) for k in range(count)]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(fn, range(count)))


class _Plans:
    """Plans of a finufft-like library for one set of points, cached by (type, transforms).

    Subclasses set ``lib`` (the module with ``Plan``), ``points`` (one array per dimension,
    rad/voxel) and ``opts`` (extra ``Plan`` options), and convert tensors in ``type1/type2``.
    """

    lib: Any
    points: list[Any]
    opts: dict[str, Any]

    def __init__(self, im_size: tuple[int, ...], eps: float, dtype: torch.dtype) -> None:
        self.im_size = im_size
        # complex64's round-off floor (measured on finufft 2.6: 4.2e-8 times the norm of the
        # grid's shape; 2.3e-6 at 32^3, 9.3e-6 at 128^3), with 20% room: finufft >= 2.6 refuses
        # a tolerance below it (and says so on stderr), earlier versions ran at it with a warning
        floor = _F32_FLOOR_PER_MODE * math.sqrt(sum(n * n for n in im_size)) if dtype == torch.complex64 else 0.0
        self.eps = max(eps, floor)
        self.dtype = dtype
        self._plans: dict[tuple[int, int], Any] = {}

    def plan_options(self, nufft_type: int, n_trans: int) -> dict[str, Any]:
        """Extra ``Plan`` options for one plan (subclasses may refine them)."""
        return dict(self.opts)

    def plan(self, nufft_type: int, n_trans: int, slot: int = 0) -> Any:
        """The plan for ``n_trans`` transforms of ``nufft_type`` (``slot``: one of several such
        plans, for transforms run side by side)."""
        key = (nufft_type, n_trans, slot)
        if key not in self._plans:
            while True:
                try:
                    p = self.lib.Plan(nufft_type, self.im_size, n_trans=n_trans, eps=self.eps,
                                      isign=-1 if nufft_type == 2 else 1,
                                      dtype="complex128" if self.dtype == torch.complex128 else "complex64",
                                      **self.plan_options(nufft_type, n_trans))
                    p.setpts(*self.points)
                    break
                except RuntimeError as exc:
                    # finufft >= 2.6 refuses a tolerance below what it can reach (complex64's
                    # floor is set in __init__; a low upsampfac has its own, about 2e-5 in
                    # 3D at 1.25); earlier versions ran at that floor with a warning. Ask for
                    # a looser one instead: the same accuracy either way.
                    if "tolerance too small" not in str(exc) or self.eps >= _EPS_CEILING:
                        raise
                    self.eps = min(self.eps * 2.0, _EPS_CEILING)
            self._plans[key] = p
        return self._plans[key]


class _FinufftPlans(_Plans):
    """finufft on the CPU, through numpy."""

    def __init__(self, im_size: tuple[int, ...], omega: Tensor, eps: float, dtype: torch.dtype,
                 upsampfac: float | None = None):
        import finufft

        super().__init__(im_size, eps, dtype)
        self.lib = finufft
        self.np_complex = np.complex128 if dtype == torch.complex128 else np.complex64
        real = np.float64 if dtype == torch.complex128 else np.float32
        self.points = [np.ascontiguousarray(o, dtype=real) for o in omega.detach().cpu().numpy()]
        # Threads cost more than they bring on tiny problems (milliseconds per call).
        small = len(self.points[0]) * math.prod(im_size) < 2e6
        self.opts = {"nthreads": 1} if small else {}
        if upsampfac is not None:
            self.opts["upsampfac"] = float(upsampfac)
            if upsampfac < 2.0:  # the kernel's own floor at a low upsampfac (finufft 2.6: 1.9e-5 in 3D at 1.25)
                self.eps = max(self.eps, _LOW_UPSAMPFAC_FLOOR)

    def plan_options(self, nufft_type: int, n_trans: int) -> dict[str, Any]:
        """Deterministic spreading: finufft's multithreaded type-1 spreading adds the threads'
        subgrids in the order they finish, so the last bits of the output change from run to
        run. A batch of transforms is spread one transform per thread (``spread_thread=2``),
        a single transform on one thread. Interpolation (type 2) is deterministic anyway.
        Measured: about 5% of a 40^3 motion-corrected recon (README, "Determinism"). finufft 2.6
        ignores ``spread_thread`` and spreads a batch with all threads (measured: two runs of a
        4-transform batch 9e-4 apart): there every plan of type 1 is single-threaded and
        :meth:`type1` splits a batch over side-by-side plans instead."""
        opts = dict(self.opts)
        if nufft_type == 1:
            if n_trans == 1 or not _FINUFFT_SPREAD_THREAD:
                opts["nthreads"] = 1  # (finufft >= 2.6: each batch's plans run side by side, :meth:`type1`)
            else:
                opts["spread_thread"] = 2
        return opts

    def type2(self, x: Tensor) -> Tensor:
        """(B, *im_size) -> (B, K), on the CPU through numpy."""
        xn = np.ascontiguousarray(x.detach().cpu().numpy(), dtype=self.np_complex)
        out = self.plan(2, x.shape[0]).execute(xn)
        return torch.from_numpy(out.reshape(x.shape[0], -1)).to(x.device)

    def type1(self, y: Tensor) -> Tensor:
        """(B, K) -> (B, *im_size), on the CPU through numpy."""
        yn = np.ascontiguousarray(y.detach().cpu().numpy(), dtype=self.np_complex)
        B = y.shape[0]
        if _FINUFFT_SPREAD_THREAD or self.opts.get("nthreads") == 1:
            out = self.plan(1, B).execute(yn)
        else:  # deterministic: each group of transforms spread by one thread, the groups side by side
            parts = np.array_split(yn, min(B, torch.get_num_threads()))
            out = np.concatenate([o.reshape(-1, *self.im_size) for o in side_by_side(
                lambda k: self.plan(1, len(parts[k]), slot=k).execute(np.ascontiguousarray(parts[k])), len(parts))])
        return torch.from_numpy(out.reshape(B, *self.im_size)).to(y.device)


class _PlanForward(torch.autograd.Function):
    """Type-2 NUFFT through a plans object (finufft or cufinufft); backward = exact adjoint."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, plans: Any) -> Tensor:  # type: ignore[override]
        ctx.plans = plans
        return plans.type2(x.detach())

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None]:  # type: ignore[override]
        return _PlanAdjoint.apply(grad, ctx.plans), None


class _PlanAdjoint(torch.autograd.Function):
    """Type-1 NUFFT through a plans object; backward = exact adjoint (type 2)."""

    @staticmethod
    def forward(ctx: Any, y: Tensor, plans: Any) -> Tensor:  # type: ignore[override]
        ctx.plans = plans
        return plans.type1(y.detach())

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None]:  # type: ignore[override]
        return _PlanForward.apply(grad, ctx.plans), None


class _CufinufftPlans(_Plans):  # pragma: no cover - needs a GPU with cufinufft
    """cufinufft on CUDA tensors."""

    def __init__(self, im_size: tuple[int, ...], omega: Tensor, eps: float, dtype: torch.dtype):
        import cufinufft

        super().__init__(im_size, eps, dtype)
        self.lib = cufinufft
        self.points = [o.contiguous().to(_real_dtype(dtype)) for o in omega.detach()]
        self.opts = {}

    def type2(self, x: Tensor) -> Tensor:
        out = self.plan(2, x.shape[0]).execute(x.contiguous().to(self.dtype))
        return torch.as_tensor(out, device=x.device).reshape(x.shape[0], -1)

    def type1(self, y: Tensor) -> Tensor:
        out = self.plan(1, y.shape[0]).execute(y.contiguous().to(self.dtype))
        return torch.as_tensor(out, device=y.device).reshape(y.shape[0], *self.im_size)


class NUFFT(LinearOperator):
    """Non-uniform FFT (type 2 forward, type 1 adjoint) at fixed sample positions.

    Parameters
    ----------
    im_size : sequence of int
        Grid size ``N`` (2 or 3 dimensions), fftshift convention.
    omega : Tensor, shape (ndim, K)
        Sample positions in rad/voxel, inside ``[-pi, pi]``.
    backend : str
        ``"auto"``, ``"finufft"``, ``"cufinufft"`` or ``"torchkbnufft"``.
    eps : float
        Requested accuracy for the finufft backends.
    dtype : torch.dtype
        ``torch.complex64`` (default) or ``torch.complex128``.
    upsampfac : float, optional
        finufft's oversampling of its fine grid (default: its own choice, 2 here); 1.25 makes
        a transform of a large grid several times faster at a looser accuracy (the Toeplitz
        kernel uses it). Ignored by the other backends.

    Input ``(..., *im_size)`` complex; output ``(..., K)``. Leading dimensions are batched
    (for example coils) in one call.
    """

    def __init__(self, im_size: Sequence[int], omega: Tensor, *, backend: str = "auto",
                 eps: float = 1e-6, dtype: torch.dtype = torch.complex64,
                 upsampfac: float | None = None) -> None:
        im_size = tuple(int(n) for n in im_size)
        if omega.ndim != 2 or omega.shape[0] != len(im_size):
            raise InputError(f"NUFFT: omega must have shape ({len(im_size)}, K), got {tuple(omega.shape)}")
        super().__init__(im_size, (omega.shape[1],))
        self.im_size = im_size
        self.dtype = dtype
        self.backend = resolve_backend(backend, omega.device)
        self.register_buffer("omega", omega.to(_real_dtype(dtype)), persistent=False)
        if self.backend == "finufft":
            self._plans: Any = _FinufftPlans(im_size, self.omega, eps, dtype, upsampfac)
        elif self.backend == "cufinufft":  # pragma: no cover - needs a GPU
            self._plans = _CufinufftPlans(im_size, self.omega, eps, dtype)
        else:
            import torchkbnufft as tkbn

            self._kb_forward = tkbn.KbNufft(im_size=im_size, dtype=dtype).to(omega.device)
            self._kb_adjoint = tkbn.KbNufftAdjoint(im_size=im_size, dtype=dtype).to(omega.device)

    @property
    def n_samples(self) -> int:
        return self.oshape[0]

    def forward(self, x: Tensor) -> Tensor:
        lead = x.shape[: x.ndim - len(self.im_size)]
        if self.n_samples == 0 or math.prod(lead) == 0:
            return x.new_zeros((*lead, self.n_samples), dtype=self.dtype)
        xb = x.reshape(math.prod(lead), *self.im_size).to(self.dtype)
        if self.backend in ("finufft", "cufinufft"):
            y = _PlanForward.apply(xb, self._plans)
        else:
            y = self._kb_forward(xb[:, None], self.omega)[:, 0]
        return y.reshape(*lead, self.n_samples)

    def adjoint(self, y: Tensor) -> Tensor:
        lead = y.shape[:-1]
        if self.n_samples == 0 or math.prod(lead) == 0:
            return y.new_zeros((*lead, *self.im_size), dtype=self.dtype)
        yb = y.reshape(math.prod(lead), self.n_samples).to(self.dtype)
        if self.backend in ("finufft", "cufinufft"):
            x = _PlanAdjoint.apply(yb, self._plans)
        else:
            x = self._kb_adjoint(yb[:, None], self.omega)[:, 0]
        return x.reshape(*lead, *self.im_size)

    def extra_repr(self) -> str:
        return f"im_size={self.im_size}, n_samples={self.n_samples}, backend={self.backend!r}"


def position_derivative_images(x: Tensor, im_size: Sequence[int]) -> list[Tensor]:
    """``[x (-i u_1), ..., x (-i u_nd)]``, each shaped like ``x`` (..., *N): the images whose
    type-2 NUFFTs are the derivatives of ``F(omega) x`` in the positions ``omega_d`` (rad/voxel),
    ``u = n - N//2`` the voxel index from the grid's centre (the fftshift convention)."""
    nd = len(im_size)
    out = []
    for d, n in enumerate(im_size):
        shape = [1] * nd
        shape[d] = int(n)
        u = (torch.arange(int(n), dtype=x.real.dtype, device=x.device) - int(n) // 2).reshape(shape)
        out.append(x * (-1j * u).to(x.dtype))
    return out


class _ForwardInPositions(torch.autograd.Function):
    """``y = F(omega) x``, differentiable in ``x`` and in the sample positions ``omega``.

    ``dy_j / d omega_{d,j} = sum_n x[n] (-i u_d[n]) exp(-i omega_j . u[n])``: the NUFFT of
    ``x (-i u_d)`` with ``u = n - N//2`` (voxels). For a real loss and PyTorch's complex
    gradient ``g``, the positions' gradient is ``Re(conj(g) dy/domega)`` summed over the batch.
    """

    @staticmethod
    def forward(ctx: Any, x: Tensor, omega: Tensor, nufft: NUFFT) -> Tensor:  # type: ignore[override]
        ctx.nufft = nufft
        ctx.save_for_backward(x.detach())
        return nufft.forward(x.detach())

    @staticmethod
    def backward(ctx: Any, g: Tensor) -> tuple[Tensor | None, Tensor | None, None]:  # type: ignore[override]
        (x,) = ctx.saved_tensors
        nufft: NUFFT = ctx.nufft
        gx = nufft.adjoint(g) if ctx.needs_input_grad[0] else None
        gw = None
        if ctx.needs_input_grad[1]:
            grads = []
            for xd in position_derivative_images(x, nufft.im_size):
                dy = nufft.forward(xd)  # (..., K)
                grads.append((g.conj() * dy).real.reshape(-1, dy.shape[-1]).sum(0))
            gw = torch.stack(grads).to(torch.float64)
        return gx, gw, None


def nufft_forward(x: Tensor, omega: Tensor, *, backend: str = "auto", eps: float = 1e-6) -> Tensor:
    """Type-2 NUFFT ``x (..., *N) -> (..., K)`` at positions ``omega`` (ndim, K) rad/voxel,
    differentiable in both (the positions' derivative is a NUFFT of ``x (-i u)``); the
    motion-refinement path (:mod:`mocorecon.refine`) uses it. Same semantics as
    :class:`NUFFT`."""
    im_size = tuple(x.shape[x.ndim - omega.shape[0]:])
    dtype = x.dtype if x.is_complex() else torch.complex64
    op = NUFFT(im_size, omega.detach(), backend=backend, eps=eps, dtype=dtype)
    return _ForwardInPositions.apply(x.to(dtype), omega, op)
