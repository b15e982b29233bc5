"""What the LQR and LQ-game backward passes share: the batch, the terminal value, the blocks
computed after the pass (Q, expected change, value constants), and the choice of backend.

``lqr.lqr_backward`` and ``idg.game_backward`` take inputs with any batch axes; ``flatten_batch``
checks their shapes and flattens the batch to one axis [B, ...], the layout that both backends
take: the compiled kernels (``gps_idg.maths.kernels``) and the readable reference
(``gps_idg.maths.reference``), which have the same ``lqr_pass`` / ``game_pass`` interface. The
passes return only what their time loop needs (gains, values, flags); the results compute Q,
the expected change and the value constants from them on first access, here, batched over all
steps. Shapes follow the notation block of ``gps_idg.maths.lqr``; n = dX + dW is the size of
z = [x; w], w the inputs (w = u for the LQR, [u; v] for the game).
"""

from __future__ import annotations

import math
from types import ModuleType
from typing import NamedTuple

import numpy as np

from gps_idg.maths import reference

__all__ = ["BACKENDS", "Batch", "flatten_batch", "backend_module", "q_blocks", "expected_change",
           "value_constants"]

BACKENDS = ("compiled", "reference")
"""The backends of ``lqr_backward`` / ``game_backward``: the numba kernels (default) and the
readable per-step numpy reference they are tested against."""


class Batch(NamedTuple):
    """A problem's inputs broadcast to their common batch shape ``lead`` and flattened to B
    (a named tuple: built on every pass, so cheap to build)."""

    lead: tuple[int, ...]
    """The batch shape (the broadcast leading axes of the inputs)."""
    Fm: np.ndarray
    """Dynamics [B, T, dX, n]."""
    fv: np.ndarray
    """Dynamics offsets [B, T, dX]."""
    Cm: np.ndarray
    """Cost Hessians [B, T, n, n], as given (the passes use their symmetric part)."""
    cv: np.ndarray
    """Cost gradients [B, T, n]."""

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(Fm, fv, Cm, cv), the first arguments of a backend's ``lqr_pass`` / ``game_pass``."""
        return self.Fm, self.fv, self.Cm, self.cv

    def shaped(self, arrays: tuple[np.ndarray, ...]) -> list[np.ndarray]:
        """Each [B, ...] array of `arrays` as [*lead, ...] (a view where it allows)."""
        lead = self.lead
        if len(lead) == 1:  # already so (the reshapes cost a few us of a small pass)
            return list(arrays)
        if not lead:
            return [a[0] for a in arrays]
        return [a.reshape(lead + a.shape[1:]) for a in arrays]

    def inputs(self, Fm, fv, Cm, cv) -> list[np.ndarray]:
        """The inputs broadcast to [*lead, ...]: the given arrays themselves where they already
        are (the results keep them for their lazily computed blocks and share their memory, as
        the broadcast views do otherwise)."""
        lead = self.lead
        if lead == Fm.shape[:-3] == fv.shape[:-2] == Cm.shape[:-3] == cv.shape[:-2]:
            return [Fm, fv, Cm, cv]
        return self.shaped(self.arrays)

    def terminal(self, Vxx_final, Vx_final) -> tuple[np.ndarray, np.ndarray]:
        """Terminal value Vxx_T [B, dX, dX] (symmetric part of ``Vxx_final``), Vx_T [B, dX];
        zeros where not given."""
        B, dX = self.Fm.shape[0], self.Fm.shape[2]
        if Vxx_final is None:
            Vxx_T = np.zeros((B, dX, dX))
        else:
            Vxx = np.asarray(Vxx_final, dtype=float)
            Vxx_T = np.broadcast_to(0.5 * (Vxx + np.swapaxes(Vxx, -1, -2)),
                                    self.lead + (dX, dX)).reshape(B, dX, dX)
        if Vx_final is None:
            Vx_T = np.zeros((B, dX))
        else:
            Vx = np.asarray(Vx_final, dtype=float)
            Vx_T = np.broadcast_to(Vx, self.lead + (dX,)).reshape(B, dX)
        return Vxx_T, Vx_T


def flatten_batch(Fm: np.ndarray, fv: np.ndarray, Cm: np.ndarray, cv: np.ndarray) -> Batch:
    """Check the shapes of Fm [..., T, dX, n], fv [..., T, dX], Cm [..., T, n, n], cv [..., T, n],
    broadcast their batch axes together and flatten them (ValueError on inconsistent shapes)."""
    *lead, T, dX, n = Fm.shape
    if fv.shape[-2:] != (T, dX) or Cm.shape[-3:] != (T, n, n) or cv.shape[-2:] != (T, n):
        raise ValueError(
            f"inconsistent shapes Fm {Fm.shape}, fv {fv.shape}, Cm {Cm.shape}, cv {cv.shape}"
        )
    lead = tuple(lead)
    if not lead == fv.shape[:-2] == Cm.shape[:-3] == cv.shape[:-2]:
        lead = np.broadcast_shapes(lead, fv.shape[:-2], Cm.shape[:-3], cv.shape[:-2])
    B = math.prod(lead)

    def flat(a, tail):
        # broadcast_to costs about 7 us a call, most of a small pass's overhead: only where needed
        if a.shape != lead + tail:
            a = np.broadcast_to(a, lead + tail)
        return a.reshape((B,) + tail)

    return Batch(lead, flat(Fm, (T, dX, n)), flat(fv, (T, dX)), flat(Cm, (T, n, n)),
                 flat(cv, (T, n)))


def backend_module(backend: str) -> ModuleType:
    """The module whose ``lqr_pass`` / ``game_pass`` run `backend` (ValueError if unknown).

    numba is imported here, only when the compiled backend runs."""
    if backend == "compiled":
        from gps_idg.maths import kernels

        return kernels
    if backend == "reference":
        return reference
    raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")


def q_blocks(Fm, fv, Cm, cv, Vxx, Vx) -> tuple[np.ndarray, np.ndarray]:
    """Qtt [..., T, n, n] = Cm + Fm' Vxx' Fm and Qt [..., T, n] = cv + Fm' (Vx' + Vxx' fv) of all
    steps at once from the values V_{t+1} (Vxx [..., T+1, dX, dX], Vx [..., T+1, dX])."""
    Vn = Vxx[..., 1:, :, :]
    Ft = np.swapaxes(Fm, -1, -2)
    Qtt = Cm + Ft @ Vn @ Fm
    Qt = cv + (Ft @ (Vx[..., 1:, :] + (Vn @ fv[..., None])[..., 0])[..., None])[..., 0]
    return Qtt, Qt


def expected_change(k: np.ndarray, Qw: np.ndarray, Qww: np.ndarray) -> np.ndarray:
    """[..., T, 2]: [k' Q_w, 0.5 k' Q_ww k], the expected change of J, alpha dJ0 + alpha^2 dJ1, of a
    step alpha along the feedforward k [..., T, dW]."""
    d0 = np.einsum("...i,...i->...", k, Qw)
    d1 = 0.5 * np.einsum("...i,...ij,...j->...", k, Qww, k)
    return np.stack([d0, d1], axis=-1)


def value_constants(fv: np.ndarray, Vxx: np.ndarray, Vx: np.ndarray, dJ: np.ndarray) -> np.ndarray:
    """Vc [..., T+1]: Vc_T = 0, Vc_t = Vc_{t+1} + fv'Vx' + 0.5 fv'Vxx' fv + dJ0 + dJ1."""
    Vn = Vxx[..., 1:, :, :]
    step = (np.einsum("...i,...i->...", fv, Vx[..., 1:, :])
            + 0.5 * np.einsum("...i,...ij,...j->...", fv, Vn, fv) + dJ.sum(-1))
    Vc = np.zeros(step.shape[:-1] + (step.shape[-1] + 1,))
    Vc[..., :-1] = np.cumsum(step[..., ::-1], axis=-1)[..., ::-1]
    return Vc
