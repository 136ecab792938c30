"""Collisions and lubrication (method.md section 6) with the particle sub-steps of section 7.

Model (Costa et al. 2015, the corrected formulas of method.md):

- Lubrication (17'), (18'), (19) for a gap h >= 0, switched on by ``ContactParams.lubrication``: dF
  = -6 pi mu a u_n [lambda(e) - lambda(r(e)) - (the same at 3 eps_dx)] n_ij, r(e) = (e^3 +
  eps_dx^3)^(1/3), e = max(eps, eps_sigma), no correction at eps >= 3 eps_dx or in contact (h < 0)
  (the smooth switch-on of (17), ``laws.lubrication_factor``). A wall: a = R_i, eps = h / R_i,
  Brenner's lambda_pw (19); for the pipe wall h = R_pipe - |r_c| - R_i in the cross-section, the
  normal is radial, and the singular term carries the concave-gap factor kappa (``pipe_curvature``,
  +24 % for a 1 mm sphere in a 5 mm pipe). A pair: Jeffrey & Onishi's near-field terms in the
  relative normal velocity (18'), a = a_1 = max(R_i, R_j), beta = a_2 / a_1 <= 1, eps = xi = 2 h /
  (R_i + R_j); the singular term is 6 pi mu (R_i R_j / (R_i + R_j))^2 u_n / h, symmetric in the
  radii; the O(xi ln xi) term, which is not, is the larger sphere's, and b gets exactly -F
  (momentum is conserved).
- Cut-offs: with a grid (``ContactParams.grid_spacing`` dx > 0) h_dx = c dx (N / 8)^q, the gap
  below which the grid no longer resolves the squeeze flow (N = 2 R / dx cells per diameter, R =
  R_i for a wall, (R_i + R_j) / 2 for a pair; c, q measured by benchmarks/validate_squeeze.py,
  docs/validation_bounce.md; ``ContactParams.cutoff_gap``), eps_dx = h_dx / R; without a grid,
  Costa's radius fractions eps_pp,dx, eps_pw,dx. eps_sigma = 0.001 stays a fraction of the radius
  (roughness).
- Soft-sphere contact for an overlap delta_n = -h > 0, linear spring-dashpot (20)-(25) with the
  Coulomb cap on magnitudes (23), torques (27).

Unequal spheres (the two sizes of the paper) **[open]**: a pair uses its own radii R_i, R_j and
its own reduced mass m_e = (1/m_i + 1/m_j)^-1 (22) in k_n, eta_n, k_t, eta_t, and the unequal-radii
lubrication above. A fixed particle has infinite mass in m_e (like a wall).

Tangential history **[open]**: each contact keeps delta_t (the integral of the tangential
contact-point velocity), rotated into the current tangent plane (its length kept) every sub-step
and reset when the contact ends. When the trial force F_t = -k_t delta_t - eta_t u_t exceeds
mu_c |F_n| the force is capped on its magnitude and the spring is not loaded further while
sliding (delta_t keeps its previous length if the slip would stretch it, and k_t |delta_t| <=
mu_c |F_n|). This keeps the stored elastic energy from growing by itself: a dry gas never gains
energy, while gross sliding and sticking follow their analytic rebounds.

Time integration (34)-(36), Crank-Nicolson in the contact force made explicit as a
predictor-corrector with one force evaluation per sub-step (Heun's method, with the force of the
predicted state reused as the old force of the next sub-step):

    predictor   u* = u^{q-1} + du_fluid / r + h F^{q-1} / m,   x* = x^{q-1} + h (u^{q-1} + u*) / 2
    force       F^q = F(x*, u*)   (delta_t advanced with the mid-step velocity (u^{q-1} + u*) / 2)
    corrector   u^q = u^{q-1} + du_fluid / r + (h / 2) (F^q + F^{q-1}) / m              (34), (36)
                x^q = x^{q-1} + (h / 2) (u^q + u^{q-1})                                   (35)

x* - x^q = O(h^3), so the scheme is second order. It is stable for the spring while omega h < 2
(omega = pi / T_c at most: a collision takes T_c / h ~ 10^3 sub-steps) and for the lubrication
damping while h 6 pi mu a lambda(eps_sigma) / m_e < 2 (about 0.02 at the paper's values).

Modules: ``laws`` (the force laws (17)-(25) and their parameter record ``ContactLaw``),
``neighbours`` (the cell-list search, shared with ``engine.placement``), ``forces`` (pairs and
walls, (26)-(29)), ``integration`` (the sub-steps (34)-(36) and the contact-free update),
``state`` (``ContactState``, ``ContactSetup``), ``diagnostics`` (spring energy, overlaps),
``jit`` (each kernel body compiled as a parallel kernel and its serial twin). The walls reach
the kernels as the named record ``rigid.Walls`` (``Geometry.kernel_walls``).
"""

from __future__ import annotations

from pipebed.engine.contacts.diagnostics import elastic_energy, max_overlaps
from pipebed.engine.contacts.integration import advance, free_motion
from pipebed.engine.contacts.laws import lubrication_factor, lubrication_reach
from pipebed.engine.contacts.state import ContactSetup, ContactState

__all__ = [
    "ContactSetup",
    "ContactState",
    "advance",
    "elastic_energy",
    "free_motion",
    "lubrication_factor",
    "lubrication_reach",
    "max_overlaps",
]
