"""The augmented SENSE encoding operator (DESIGN section 3; Bammer et al. 2007).

    E = Phase . NUFFT(rotated positions) . Sensitivity

``E x`` gives, for every kept sample ``j`` of motion state ``s(j)`` and coil ``c``,
``exp(-i phi_j) sum_n C_{s,c}[n] x[n] exp(-i omega_j . (n - N//2))``. The normal operator
``E^H E`` does not depend on the phases, so it is applied as a Toeplitz convolution
(:class:`~mocorecon.operators.toeplitz.ToeplitzNormal`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .base import LinearOperator
from .nufft import NUFFT, side_by_side
from .sensitivity import PhaseOp
from .toeplitz import ToeplitzNormal, toeplitz_kernel

__all__ = ["EncodingOperator"]


class EncodingOperator(LinearOperator):
    """Motion-aware multi-coil encoding ``x (..., *N) -> y (..., C, K)``.

    Parameters
    ----------
    maps : Tensor, shape (C, *N) or (S, C, *N)
        Coil sensitivities in the reference pose; one set per motion state.
    omega : Tensor, shape (ndim, K)
        Rotated sample positions ``R^T k``, converted to rad/voxel, inside ``[-pi, pi]``.
    phi : Tensor, shape (K,), optional
        Translation phase per sample in rad, applied as ``exp(-i phi)``.
    state : Tensor of int, shape (K,), optional
        Motion state of each sample (indexes the first axis of ``maps``).
    backend : str
        NUFFT backend (see :mod:`mocorecon.operators.nufft`).
    toeplitz : bool
        Apply ``normal`` with the Toeplitz operator (default) instead of a NUFFT pair.
    coil_chunk : int
        Coils transformed together (bounds the NUFFT and FFT workspaces).
    eps, upsampfac : float, optional
        finufft's accuracy and upsampling for ``forward`` and ``adjoint`` (see
        :class:`~mocorecon.operators.nufft.NUFFT`).
    weights : Tensor, shape (K,), optional
        Real sample weights ``W`` (density compensation). ``normal`` is then
        ``E^H W E`` and :meth:`weighted_adjoint` gives ``E^H W y``: the weighted least-squares
        problem, which converges in far fewer CG iterations for non-uniform sampling.
        ``forward`` and ``adjoint`` stay the plain ``E`` and ``E^H``.
    """

    def __init__(self, maps: Tensor, omega: Tensor, phi: Tensor | None = None, *,
                 state: Tensor | None = None, backend: str = "auto", toeplitz: bool = True,
                 dtype: torch.dtype = torch.complex64, weights: Tensor | None = None, coil_chunk: int = 8,
                 eps: float = 1e-6, upsampfac: float | None = None) -> None:
        if maps.ndim == omega.shape[0] + 1:
            maps = maps[None]
        n_states, n_coils = maps.shape[:2]
        im_size = tuple(maps.shape[2:])
        K = omega.shape[1]
        super().__init__(im_size, (n_coils, K))
        self.im_size = im_size
        self.n_coils = n_coils
        self.dtype = dtype
        self.register_buffer("maps", maps.to(dtype), persistent=False)
        if state is None:
            state = torch.zeros(K, dtype=torch.long, device=omega.device)
        # Group samples by state once; every state's samples are then one contiguous NUFFT.
        order = torch.argsort(state, stable=True)
        counts = torch.bincount(state, minlength=n_states).tolist()
        self.register_buffer("order", order, persistent=False)
        self.register_buffer("inverse_order", torch.argsort(order), persistent=False)
        self.counts = counts
        omega_sorted = omega[:, order]
        self.nuffts = torch.nn.ModuleList()
        start = 0
        for c in counts:
            self.nuffts.append(NUFFT(im_size, omega_sorted[:, start : start + c], backend=backend,
                                     dtype=dtype, eps=eps, upsampfac=upsampfac))
            start += c
        self.backend = self.nuffts[0].backend if len(self.nuffts) else backend
        self.phase = PhaseOp(phi) if phi is not None else None
        self.use_toeplitz = toeplitz
        self.coil_chunk = max(1, int(coil_chunk))
        self._omega_sorted = omega_sorted
        self.weights = None if weights is None else weights.to(self.maps.real.dtype)
        self._weights_sorted = None if weights is None else self.weights[order]
        self._toeplitz: ToeplitzNormal | None = None

    @property
    def n_states(self) -> int:
        return self.maps.shape[0]

    def toeplitz_normal(self) -> ToeplitzNormal:
        """The Toeplitz normal operator (kernels computed on first use, then cached)."""
        if self._toeplitz is None:
            starts = [sum(self.counts[:s]) for s in range(len(self.counts))]

            def kernel(s: int) -> Tensor:
                a, b = starts[s], starts[s] + self.counts[s]
                w = None if self._weights_sorted is None else self._weights_sorted[a:b]
                return toeplitz_kernel(self._omega_sorted[:, a:b], self.im_size, w, backend=self.backend,
                                       dtype=self.dtype)

            if self.backend == "finufft":
                # one state's kernel per thread: finufft spreads a single transform on one thread
                # (deterministic, operators/nufft.py), so the states run side by side instead
                # (measured on 2 cores, 4 states of 115k samples on the 2x grid of 72x64x64: 0.99 -> 0.63 s,
                # the same bytes)
                kernels = side_by_side(kernel, len(self.counts))
            else:
                kernels = [kernel(s) for s in range(len(self.counts))]
            self._toeplitz = ToeplitzNormal(torch.stack(kernels), self.maps, coil_chunk=self.coil_chunk)
        return self._toeplitz

    def forward(self, x: Tensor) -> Tensor:
        nd = len(self.im_size)
        x = x.to(self.dtype).unsqueeze(-nd - 1)  # (..., 1, *N)
        k = self.coil_chunk
        parts = [torch.cat([nufft(x * self.maps[s, c0:c0 + k]) for c0 in range(0, self.n_coils, k)], dim=-2)
                 for s, nufft in enumerate(self.nuffts)]
        y = torch.cat(parts, dim=-1)[..., self.inverse_order]
        return self.phase(y) if self.phase is not None else y

    def adjoint(self, y: Tensor) -> Tensor:
        nd = len(self.im_size)
        y = y.to(self.dtype)
        if self.phase is not None:
            y = self.phase.adjoint(y)
        y = y[..., self.order]
        out, start, k = None, 0, self.coil_chunk
        for s, (nufft, c) in enumerate(zip(self.nuffts, self.counts)):
            for c0 in range(0, self.n_coils, k):
                ys = y[..., c0:c0 + k, start : start + c]
                xs = (nufft.adjoint(ys) * self.maps[s, c0:c0 + k].conj()).sum(-nd - 1)
                out = xs if out is None else out + xs
            start += c
        return out

    def weighted_adjoint(self, y: Tensor) -> Tensor:
        """``E^H W y`` (``E^H y`` without weights)."""
        return self.adjoint(y if self.weights is None else y * self.weights.to(y.real.dtype))

    def normal(self, x: Tensor) -> Tensor:
        """``E^H W E x`` (``E^H E x`` without weights)."""
        if self.use_toeplitz:
            return self.toeplitz_normal()(x.to(self.dtype))
        return self.weighted_adjoint(self.forward(x))
