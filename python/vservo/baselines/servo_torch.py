"""The servo's closed-form solve (SPEC 4) written differentiably in torch, from the per-(channel,
level) terms that the Rust core computes (``vs_dynamics::servo::ChannelTerms``):

    H = sum_k w_k JJ_k + diag(lambda),   g = sum_k w_k Jz_k,   u = clip(H^-1 g, -1, 1)

with JJ_k = J_k^T J_k / |y_k|, Jz_k = J_k^T z_k / |y_k| and z = y* - f(y, 0). The features and
Jacobians never change with theta, so the Rust core computes the terms once per observation
(:func:`servo_terms`) and torch differentiates u with respect to theta = (w, lambda): the
policy mean of the TRPO baseline on the servo's weights (paper appendix; sqrt-parametrized
w and lambda). Rules kept from the Rust solve: a system that is not positive definite gives
u = 0 (Cholesky fails), and the solution is clipped to the action box.
"""

from __future__ import annotations

from typing import Any, Dict, Tuple, Union

import numpy as np
import torch

from .. import _core

#: (i, j) of the 10 packed upper-triangle entries of jj (vs_dynamics::servo::sym4_index).
SYM4 = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3)]


def servo_terms(model: "_core.BilinearDynamics", features: np.ndarray,
                goals: np.ndarray, servo: Union[str, Dict[str, Any]] = "paper"
                ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The servo terms of a batch (``vservo._core.servo_terms``): raw features and raw goal
    features float32 (N, C, 32, 32) -> zz (N, n_cl), jz (N, n_cl, 4), jj (N, n_cl, 10), all
    float64, index k = l * C + c. ``servo``: the servo spec whose terms these are (see
    "The servo spec" in :mod:`vservo`; default the paper's): its window weighs them, so they
    are those of ``ServoPolicy(..., servo=servo)``. These terms of one step carry no state,
    so a spec with a feedforward is a ValueError (``_core.ServoTermsBatch`` serves those,
    :class:`vservo.baselines.trpo.ServoTermsObs`); the torch solve below is the clip mode's."""
    return _core.servo_terms(model, np.ascontiguousarray(features, np.float32),
                             np.ascontiguousarray(goals, np.float32), servo)


def unpack_jj(jj: torch.Tensor) -> torch.Tensor:
    """Packed upper triangles (..., 10) -> symmetric matrices (..., 4, 4)."""
    out = jj.new_zeros(jj.shape[:-1] + (4, 4))
    for k, (i, j) in enumerate(SYM4):
        out[..., i, j] = jj[..., k]
        out[..., j, i] = jj[..., k]
    return out


def normal_equations(jz: torch.Tensor, jj: torch.Tensor, w: torch.Tensor,
                     lam: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """H (N, 4, 4) and g (N, 4) for terms jz (N, n_cl, 4), jj (N, n_cl, 10) and weights
    w (n_cl,), lambda (4,)."""
    h = torch.einsum("k,nkij->nij", w, unpack_jj(jj)) + torch.diag_embed(lam).expand(
        jz.shape[0], 4, 4)
    g = torch.einsum("k,nki->ni", w, jz)
    return h, g


def servo_action(jz: torch.Tensor, jj: torch.Tensor, w: torch.Tensor, lam: torch.Tensor,
                 clip: bool = True) -> torch.Tensor:
    """u = H^-1 g (N, 4), clipped to [-1, 1] when ``clip``; rows whose H is not positive
    definite (or whose solution is not finite) get u = 0, as in the Rust servo. Differentiable
    in w and lambda (and in the terms)."""
    h, g = normal_equations(jz, jj, w, lam)
    chol, info = torch.linalg.cholesky_ex(h)
    ok = info == 0
    eye = torch.eye(4, dtype=h.dtype, device=h.device).expand_as(h)
    # Failed rows solve with the identity (finite, no NaN in the graph) and are then zeroed.
    chol = torch.where(ok[:, None, None], chol, eye)
    u = torch.cholesky_solve(g.unsqueeze(-1), chol).squeeze(-1)
    ok = ok & torch.isfinite(u).all(dim=-1)
    u = torch.where(ok[:, None], u, torch.zeros_like(u))
    return u.clamp(-1.0, 1.0) if clip else u


def servo_objective(zz: torch.Tensor, jz: torch.Tensor, jj: torch.Tensor, w: torch.Tensor,
                    lam: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The servo objective sum_k w_k |z_k - J_k u|^2 / |y_k| + sum_j lambda_j u_j^2 (N,)."""
    quad = torch.einsum("ni,nkij,nj->nk", u, unpack_jj(jj), u)
    lin = torch.einsum("ni,nki->nk", u, jz)
    return (w * (zz - 2 * lin + quad)).sum(-1) + (lam * u * u).sum(-1)
