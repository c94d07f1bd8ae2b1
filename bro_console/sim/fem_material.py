"""Compressible Neo-Hookean material and its per-element kernels for linear tetrahedra (SPEC section 7).

Energy density (log barrier, infinite as J -> 0+ so no element can invert)::

    psi(F) = mu / 2 (I1 - 3) - mu ln J + lambda / 2 (ln J)^2,   I1 = tr(F^T F),  J = det F
    P = dpsi/dF = mu (F - F^-T) + lambda ln J F^-T

Linear tets: F = sum_a x_a G_a^T is constant per element, with x_a the deformed node positions and G_a
the rest shape-function gradients dN_a/dX (rows of G (4, 3)). Element energy W = V psi(F), gradient
dW/dx_a = V P G_a, Hessian d2W/dx_a dx_b = V G_a^T dP/dF G_b.

The Hessian dP/dF (9x9) is diagonalised analytically (Smith, de Goes, Kim, "Analytic eigensystems for
isotropic distortion energies", ACM TOG 2019; Teran et al., SCA 2005) from the SVD F = U diag(s) V^T:
- three scaling modes U diag(e) V^T, e the eigenvectors of the 3x3 Hessian of psi(s1, s2, s3),
  A = diag(mu - c / s_i^2) + lambda (1/s)(1/s)^T with c = lambda ln J - mu;
- per pair (i, j) a twist mode (u_i v_j^T - u_j v_i^T)/sqrt2 with eigenvalue mu + c / (s_i s_j) and a
  flip mode (u_i v_j^T + u_j v_i^T)/sqrt2 with eigenvalue mu - c / (s_i s_j).
Projected Newton clamps these nine eigenvalues at 0, so no 9x9 eigen-decomposition is needed: the SVD
comes from a Jacobi eigen-solve of F^T F. The exact Hessian needs no SVD at all:
dP_ij/dF_kl = mu d_ik d_jl + (mu - lambda ln J) Finv_jk Finv_li + lambda Finv_ji Finv_lk.

The kernels are compiled with numba (cached on disk) and loop over all tets of a mesh in one call,
single-threaded (the target machine's 2 cores are shared; threads only contended).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

_JACOBI_SWEEPS = 8
_SQRT_HALF = float(np.sqrt(0.5))


@dataclass(frozen=True)
class NeoHookeanMaterial:
    """Compressible Neo-Hookean tissue.

    Attributes:
        youngs_modulus_pa: Young's modulus E in Pa (> 0).
        poisson_ratio: Poisson ratio nu in (-1, 0.5).
        density_kg_m3: mass density in kg/m^3 (>= 0).
    """

    youngs_modulus_pa: float
    poisson_ratio: float = 0.45
    density_kg_m3: float = 1000.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.youngs_modulus_pa) and self.youngs_modulus_pa > 0.0):
            raise ValueError(f"youngs_modulus_pa must be positive and finite, got {self.youngs_modulus_pa}")
        if not (np.isfinite(self.poisson_ratio) and -1.0 < self.poisson_ratio < 0.5):
            raise ValueError(f"poisson_ratio must be in (-1, 0.5), got {self.poisson_ratio}")
        if not (np.isfinite(self.density_kg_m3) and self.density_kg_m3 >= 0.0):
            raise ValueError(f"density_kg_m3 must be >= 0 and finite, got {self.density_kg_m3}")

    @property
    def mu(self) -> float:
        """Lame shear modulus E / (2 (1 + nu)), Pa."""
        return self.youngs_modulus_pa / (2.0 * (1.0 + self.poisson_ratio))

    @property
    def lam(self) -> float:
        """Lame first parameter E nu / ((1 + nu)(1 - 2 nu)), Pa."""
        nu = self.poisson_ratio
        return self.youngs_modulus_pa * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))


def shape_gradients(rest_elements: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rest shape-function gradients and volumes of linear tets.

    Args:
        rest_elements: (T, 4, 3) float64 rest node positions per tet, metres.
    Returns:
        G: (T, 4, 3) rows dN_a/dX in 1/m, so that F = sum_a x_a G_a^T.
        volumes: (T,) signed rest volumes, m^3.
    """
    dm = np.swapaxes(rest_elements[:, 1:] - rest_elements[:, :1], 1, 2)  # columns X_a - X_0
    dm_inv = np.linalg.inv(dm)
    g = np.empty_like(rest_elements)
    g[:, 1:] = dm_inv
    g[:, 0] = -dm_inv.sum(axis=1)
    return g, np.linalg.det(dm) / 6.0


def deformation_gradients(elements: np.ndarray, g: np.ndarray) -> np.ndarray:
    """F = sum_a x_a G_a^T per tet: elements (T, 4, 3) deformed positions, g (T, 4, 3) -> (T, 3, 3)."""
    return np.einsum("tai,taj->tij", elements, g)


@numba.njit(cache=True, inline="always")
def _deformation_gradient(x: np.ndarray, tets: np.ndarray, g: np.ndarray, t: int, f: np.ndarray) -> None:
    """F of tet t into f (3, 3): F_ij = sum_a x[tets[t, a], i] G[t, a, j]."""
    n0, n1, n2, n3 = tets[t, 0], tets[t, 1], tets[t, 2], tets[t, 3]
    for i in range(3):
        for j in range(3):
            f[i, j] = x[n0, i] * g[t, 0, j] + x[n1, i] * g[t, 1, j] + x[n2, i] * g[t, 2, j] + x[n3, i] * g[t, 3, j]


@numba.njit(cache=True, inline="always")
def _det3(f: np.ndarray) -> float:
    return (
        f[0, 0] * (f[1, 1] * f[2, 2] - f[1, 2] * f[2, 1])
        - f[0, 1] * (f[1, 0] * f[2, 2] - f[1, 2] * f[2, 0])
        + f[0, 2] * (f[1, 0] * f[2, 1] - f[1, 1] * f[2, 0])
    )


@numba.njit(cache=True)
def _jacobi_eigh3(a: np.ndarray, values: np.ndarray, vectors: np.ndarray) -> None:
    """Symmetric 3x3 eigen-decomposition by cyclic Jacobi; a is overwritten, vectors are columns."""
    for i in range(3):
        for j in range(3):
            vectors[i, j] = 1.0 if i == j else 0.0
    for _ in range(_JACOBI_SWEEPS):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        scale = a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2]
        if off <= 1e-32 * scale:
            break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq = a[p, q]
            if apq == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * apq)
            t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
            if theta < 0.0:
                t = -t
            c = 1.0 / np.sqrt(t * t + 1.0)
            s = t * c
            for r in range(3):  # a <- a R (columns p, q)
                arp, arq = a[r, p], a[r, q]
                a[r, p] = c * arp - s * arq
                a[r, q] = s * arp + c * arq
            for r in range(3):  # a <- R^T a (rows p, q)
                apr, aqr = a[p, r], a[q, r]
                a[p, r] = c * apr - s * aqr
                a[q, r] = s * apr + c * aqr
            for r in range(3):
                vrp, vrq = vectors[r, p], vectors[r, q]
                vectors[r, p] = c * vrp - s * vrq
                vectors[r, q] = s * vrp + c * vrq
    for i in range(3):
        values[i] = a[i, i]


@numba.njit(cache=True)
def _svd3(f: np.ndarray, u: np.ndarray, s: np.ndarray, v: np.ndarray, c: np.ndarray, fv: np.ndarray) -> None:
    """F = U diag(s) V^T for det F > 0, s sorted descending, U and V rotations; c, fv: (3, 3) scratch."""
    for i in range(3):
        for j in range(3):
            c[i, j] = f[0, i] * f[0, j] + f[1, i] * f[1, j] + f[2, i] * f[2, j]
    _jacobi_eigh3(c, s, fv)
    # order the eigenpairs by decreasing eigenvalue (a three-element sorting network)
    i0, i1, i2 = 0, 1, 2
    if s[i0] < s[i1]:
        i0, i1 = i1, i0
    if s[i1] < s[i2]:
        i1, i2 = i2, i1
    if s[i0] < s[i1]:
        i0, i1 = i1, i0
    s0, s1, s2 = np.sqrt(max(s[i0], 0.0)), np.sqrt(max(s[i1], 0.0)), np.sqrt(max(s[i2], 0.0))
    for i in range(3):
        v[i, 0], v[i, 1], v[i, 2] = fv[i, i0], fv[i, i1], fv[i, i2]
    s[0], s[1], s[2] = s0, s1, s2
    if _det3(v) < 0.0:
        for i in range(3):
            v[i, 2] = -v[i, 2]
    # U from F V, orthonormalised (Gram-Schmidt, largest singular value first); u3 = u1 x u2 keeps det U = 1.
    for i in range(3):
        for k in range(3):
            fv[i, k] = f[i, 0] * v[0, k] + f[i, 1] * v[1, k] + f[i, 2] * v[2, k]
    n0 = np.sqrt(fv[0, 0] ** 2 + fv[1, 0] ** 2 + fv[2, 0] ** 2)
    for i in range(3):
        u[i, 0] = fv[i, 0] / n0
    d = u[0, 0] * fv[0, 1] + u[1, 0] * fv[1, 1] + u[2, 0] * fv[2, 1]
    for i in range(3):
        u[i, 1] = fv[i, 1] - d * u[i, 0]
    n1 = np.sqrt(u[0, 1] ** 2 + u[1, 1] ** 2 + u[2, 1] ** 2)
    for i in range(3):
        u[i, 1] /= n1
    u[0, 2] = u[1, 0] * u[2, 1] - u[2, 0] * u[1, 1]
    u[1, 2] = u[2, 0] * u[0, 1] - u[0, 0] * u[2, 1]
    u[2, 2] = u[0, 0] * u[1, 1] - u[1, 0] * u[0, 1]
    # s3 with its sign from det F (s1 s2 s3 = J exactly).
    s[2] = _det3(f) / (s[0] * s[1])


@numba.njit(cache=True)
def _energies_kernel(x, tets, g, vol, mu, lam, out):
    f = np.empty((3, 3))
    for t in range(tets.shape[0]):
        _deformation_gradient(x, tets, g, t, f)
        j = _det3(f)
        if j <= 0.0:
            out[t] = np.inf
            continue
        i1 = 0.0
        for p in range(3):
            for q in range(3):
                i1 += f[p, q] * f[p, q]
        log_j = np.log(j)
        out[t] = vol[t] * (0.5 * mu * (i1 - 3.0) - mu * log_j + 0.5 * lam * log_j * log_j)


@numba.njit(cache=True, inline="always")
def _cofactor(f: np.ndarray, cof: np.ndarray) -> None:
    """cof(F) = J F^-T into cof (3, 3)."""
    for p in range(3):
        for q in range(3):
            p1, p2 = (p + 1) % 3, (p + 2) % 3
            q1, q2 = (q + 1) % 3, (q + 2) % 3
            cof[p, q] = f[p1, q1] * f[p2, q2] - f[p1, q2] * f[p2, q1]


@numba.njit(cache=True)
def _gradients_kernel(x, tets, g, vol, mu, lam, out):
    f = np.empty((3, 3))
    cof = np.empty((3, 3))
    for t in range(tets.shape[0]):
        _deformation_gradient(x, tets, g, t, f)
        j = _det3(f)
        _cofactor(f, cof)
        coef = (lam * np.log(j) - mu) / j
        for a in range(4):
            for i in range(3):
                acc = 0.0
                for k in range(3):
                    acc += (mu * f[i, k] + coef * cof[i, k]) * g[t, a, k]
                out[t, a, i] = vol[t] * acc


@numba.njit(cache=True)
def _exact_hessians_kernel(x, tets, g, vol, mu, lam, out):
    """Closed form: V [mu (G_a . G_b) d_ik + (mu - lam ln J) B_ak B_bi + lam B_ai B_bk], B_a = F^-T G_a."""
    f = np.empty((3, 3))
    cof = np.empty((3, 3))
    b = np.empty((4, 3))
    for t in range(tets.shape[0]):
        _deformation_gradient(x, tets, g, t, f)
        j = _det3(f)
        _cofactor(f, cof)
        for a in range(4):
            for i in range(3):
                b[a, i] = (cof[i, 0] * g[t, a, 0] + cof[i, 1] * g[t, a, 1] + cof[i, 2] * g[t, a, 2]) / j
        twist = mu - lam * np.log(j)
        for a in range(4):
            for c in range(4):
                gg = mu * (g[t, a, 0] * g[t, c, 0] + g[t, a, 1] * g[t, c, 1] + g[t, a, 2] * g[t, c, 2])
                for i in range(3):
                    for k in range(3):
                        value = twist * b[a, k] * b[c, i] + lam * b[a, i] * b[c, k]
                        if i == k:
                            value += gg
                        out[t, 3 * a + i, 3 * c + k] = vol[t] * value


@numba.njit(cache=True)
def _projected_hessians_kernel(x, tets, g, vol, mu, lam, out):
    f = np.empty((3, 3))
    u = np.empty((3, 3))
    s = np.empty(3)
    v = np.empty((3, 3))
    scratch1 = np.empty((3, 3))
    scratch2 = np.empty((3, 3))
    a3 = np.empty((3, 3))
    scale_values = np.empty(3)
    scale_vectors = np.empty((3, 3))
    w = np.empty((4, 3))
    values = np.empty(9)
    coeff = np.zeros((9, 4, 3))  # mode image in the left singular basis: Q_m G_a = U coeff[m, a]
    images = np.empty((9, 12))
    for t in range(tets.shape[0]):
        _deformation_gradient(x, tets, g, t, f)
        _svd3(f, u, s, v, scratch1, scratch2)
        c = lam * np.log(s[0] * s[1] * s[2]) - mu
        for p in range(3):
            for q in range(3):
                a3[p, q] = lam / (s[p] * s[q])
            a3[p, p] += mu - c / (s[p] * s[p])
        _jacobi_eigh3(a3, scale_values, scale_vectors)
        # w[a, j] = v_j . G_a: the shape gradients in the right singular basis.
        for a in range(4):
            for k in range(3):
                w[a, k] = v[0, k] * g[t, a, 0] + v[1, k] * g[t, a, 1] + v[2, k] * g[t, a, 2]
        coeff[:] = 0.0
        for k in range(3):
            values[k] = scale_values[k]
            for a in range(4):
                for i in range(3):
                    coeff[k, a, i] = scale_vectors[i, k] * w[a, i]
        for m, (i, j) in enumerate(((0, 1), (0, 2), (1, 2))):
            ratio = c / (s[i] * s[j])
            values[3 + m] = mu + ratio  # twist
            values[6 + m] = mu - ratio  # flip
            for a in range(4):
                coeff[3 + m, a, i] = _SQRT_HALF * w[a, j]
                coeff[3 + m, a, j] = -_SQRT_HALF * w[a, i]
                coeff[6 + m, a, i] = _SQRT_HALF * w[a, j]
                coeff[6 + m, a, j] = _SQRT_HALF * w[a, i]
        for m in range(9):
            if values[m] < 0.0:
                values[m] = 0.0
            for a in range(4):
                for i in range(3):
                    images[m, 3 * a + i] = u[i, 0] * coeff[m, a, 0] + u[i, 1] * coeff[m, a, 1] + u[i, 2] * coeff[m, a, 2]
        for p in range(12):
            for q in range(p, 12):
                acc = 0.0
                for m in range(9):
                    acc += values[m] * images[m, p] * images[m, q]
                out[t, p, q] = vol[t] * acc
                out[t, q, p] = vol[t] * acc


def element_energies(
    positions: np.ndarray, tets: np.ndarray, g: np.ndarray, volumes: np.ndarray, mu: float, lam: float
) -> np.ndarray:
    """W = V psi(F) per tet -> (T,) J; +inf for a tet with det F <= 0.

    Args:
        positions: (V, 3) float64 deformed node positions, metres; tets (T, 4) int64;
        g: (T, 4, 3) shape gradients; volumes (T,) rest volumes; mu, lam: Lame parameters, Pa.
    """
    out = np.empty(tets.shape[0])
    _energies_kernel(positions, tets, g, volumes, float(mu), float(lam), out)
    return out


def element_gradients(
    positions: np.ndarray, tets: np.ndarray, g: np.ndarray, volumes: np.ndarray, mu: float, lam: float
) -> np.ndarray:
    """dW/dx per tet -> (T, 4, 3) N, V P G_a for node a. Every tet must have det F > 0."""
    out = np.empty((tets.shape[0], 4, 3))
    _gradients_kernel(positions, tets, g, volumes, float(mu), float(lam), out)
    return out


def element_hessians(
    positions: np.ndarray,
    tets: np.ndarray,
    g: np.ndarray,
    volumes: np.ndarray,
    mu: float,
    lam: float,
    project: bool = True,
) -> np.ndarray:
    """d2W/dx2 per tet -> (T, 12, 12), dof order 3 a + i (node a, coordinate i). det F > 0 required.

    project=True clamps the nine eigenvalues of dP/dF at 0 (analytic eigensystem, module docstring), so
    every element Hessian is positive semi-definite (projected Newton); project=False gives the exact
    Hessian from its closed form (no SVD, several times cheaper).
    """
    out = np.empty((tets.shape[0], 12, 12))
    kernel = _projected_hessians_kernel if project else _exact_hessians_kernel
    kernel(positions, tets, g, volumes, float(mu), float(lam), out)
    return out
