"""The low-storage RK3 scheme of method.md section 3 as data (Wray 1990; Rai & Moin 1991).

u* = u^{k-1} + dt (alpha_k rhs^{k-1} + beta_k rhs^{k-2} - zeta_k grad p^{k-1})     (5)
zeta_k = alpha_k + beta_k; the zetas sum to one over the three stages.
"""

import numpy as np

ALPHA = np.array([32.0, 25.0, 45.0]) / 60.0
BETA = np.array([0.0, -17.0, -25.0]) / 60.0
ZETA = ALPHA + BETA
