"""A small linear-operator base class (after sigpy's ``Linop`` and MRpro's operators).

An operator is a :class:`torch.nn.Module` with ``forward`` and ``adjoint``. ``.H`` is the
adjoint operator (cached), ``op @ other`` composes (``other`` first), and ``.normal(x)``
applies ``A^H A``; subclasses override ``normal`` to plug in a faster normal operator
(Toeplitz). Operators return plain tensors and broadcast over leading batch dimensions.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

__all__ = ["LinearOperator", "AdjointOperator", "ComposedOperator"]


class LinearOperator(nn.Module):
    """Base class: a linear map from ``ishape`` to ``oshape`` (trailing dimensions).

    Parameters
    ----------
    ishape, oshape : sequence of int
        Trailing shapes of the input and the output; leading dimensions broadcast.
    """

    def __init__(self, ishape: Sequence[int], oshape: Sequence[int]) -> None:
        super().__init__()
        self.ishape = tuple(int(s) for s in ishape)
        self.oshape = tuple(int(s) for s in oshape)
        self._adjoint_op: AdjointOperator | None = None

    def forward(self, x: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def adjoint(self, y: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def normal(self, x: Tensor) -> Tensor:
        """``A^H A x``; override with a faster equivalent where one exists."""
        return self.adjoint(self.forward(x))

    @property
    def H(self) -> LinearOperator:  # noqa: N802 - the usual name
        """The adjoint as an operator (cached)."""
        if self._adjoint_op is None:
            object.__setattr__(self, "_adjoint_op", AdjointOperator(self))
        return self._adjoint_op  # type: ignore[return-value]

    def __matmul__(self, other: LinearOperator) -> LinearOperator:
        if isinstance(other, LinearOperator):
            return ComposedOperator(self, other)
        return NotImplemented

    def extra_repr(self) -> str:
        return f"ishape={self.ishape}, oshape={self.oshape}"


class AdjointOperator(LinearOperator):
    """The adjoint of an operator; its adjoint is the operator itself."""

    def __init__(self, op: LinearOperator) -> None:
        super().__init__(op.oshape, op.ishape)
        object.__setattr__(self, "_op", op)  # not a submodule: avoid a reference cycle

    def forward(self, x: Tensor) -> Tensor:
        return self._op.adjoint(x)

    def adjoint(self, y: Tensor) -> Tensor:
        return self._op.forward(y)

    @property
    def H(self) -> LinearOperator:  # noqa: N802
        return self._op


class ComposedOperator(LinearOperator):
    """``outer @ inner``: apply ``inner`` first, then ``outer``."""

    def __init__(self, outer: LinearOperator, inner: LinearOperator) -> None:
        # ``outer`` broadcasts over leading dimensions, so its input shape need only be a
        # trailing part of ``inner``'s output shape (a NUFFT after coil maps, say).
        n = len(outer.ishape)
        if tuple(inner.oshape[len(inner.oshape) - n :]) != tuple(outer.ishape) or n > len(inner.oshape):
            raise ValueError(f"cannot compose: {outer.ishape} is not a trailing part of {inner.oshape}")
        super().__init__(inner.ishape, tuple(inner.oshape[: len(inner.oshape) - n]) + tuple(outer.oshape))
        self.outer = outer
        self.inner = inner

    def forward(self, x: Tensor) -> Tensor:
        return self.outer(self.inner(x))

    def adjoint(self, y: Tensor) -> Tensor:
        return self.inner.adjoint(self.outer.adjoint(y))
