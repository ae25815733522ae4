"""Iterative solvers."""

from .cg import CGResult, cg

__all__ = ["cg", "CGResult"]
