"""The plane at infinity from the 3-D homography between the groups [ZWH05 §4].

Ĥ_P = μ H⁻¹ A H: its transpose has the plane at infinity π^qa as an eigenvector of a positive
real eigenvalue (Proposition 1); which eigenvector is settled by Propositions 2 and 3, by the
modulus constraint on the induced infinite homographies, by the fit of one absolute conic, or by
points known to be at infinity; an eigenvalue whose eigenspace is more than a line (pure
reflection or translation, planar motion) is refused, or with four views or more searched.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .errors import ReconError
from .linalg import normalizing_transform_3d, orthogonal_complement, unit_rows
from .metric import iac_from_infinite_homographies


def plane_induced_homographies(cameras: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """Homographies (M - 1, 3, 3) from view 0 to view i induced by a plane (4,).

    ``H_i = (P_i Q)(P_0 Q)⁻¹`` with Q (4, 3) a basis of the plane's points; for the plane at
    infinity these are the infinite homographies H^{0i}.
    """
    Q = orthogonal_complement(plane[None])[0]
    base = np.linalg.inv(cameras[0] @ Q)
    return (cameras[1:] @ Q) @ base


def modulus_residuals(cameras: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """Modulus-constraint residual (M - 1,) of a candidate plane at infinity.

    For each view i the plane-induced homography H^{0i} is conjugate to a rotation when the
    plane is the plane at infinity and K is constant, so its three eigenvalues have one modulus;
    the residual is (max - min) / mean of those moduli.
    """
    H = plane_induced_homographies(cameras, plane)
    mod = np.abs(np.linalg.eigvals(H))
    return (mod.max(1) - mod.min(1)) / mod.mean(1)


@dataclass(frozen=True)
class PlaneTolerances:
    """The tolerances of :func:`plane_at_infinity_from_homography3d`.

    imag_tol : float
        An eigenvalue is real when |Im λ| <= imag_tol |λ|.
    near_real_tol : float
        Eigenvalues with |Im λ| <= near_real_tol |λ| and Re λ > 0 are candidates too (noise turns
        a double real root into a complex pair); the modulus constraint arbitrates.
    pair_tol : float
        Two eigenvalues closer than pair_tol · max|λ| are treated as one split double
        eigenvalue (Euclidean motion; DESIGN.md Lemma).
    double_tol : float
        The eigenspace test below applies only when another eigenvalue lies within double_tol ·
        max|λ| of the chosen one (else λ is simple and its eigenspace a line). A planar motion's
        double root splits by about 0.0045 per px of noise on the paper's scene (0.0005-0.0012
        on rendered photos); a similarity with s 1.1 keeps its s and 1 about 0.1 apart.
    planar_tol : float
        At the chosen λ, a third (second) singular value of Ĥᵀ - λI below planar_tol times the
        largest means a 2-D (3-D) eigenspace: planar motion (pure translation or mirror). 0.01
        lies between what planar motion gives on the paper's scene up to 1.5 px noise (<= 0.004)
        and what a motion with a translation of 0.3 or more along the axis gives (>= 0.066).
    same_plane_cos : float
        Candidates whose planes (in the conditioned frame) have |cos| above this are one.
    distinct_plane_cos : float
        Two candidates with similar modulus residuals are only ambiguous when their planes
        differ more than this; they are then told apart by how well one image of the absolute
        conic fits all views.
    min_search_views : int
        Views from which an eigenspace of more than a line is searched instead of refused.
    """

    imag_tol: float = 1e-3
    near_real_tol: float = 0.25
    pair_tol: float = 0.25
    double_tol: float = 0.05
    planar_tol: float = 1e-2
    same_plane_cos: float = 0.999
    distinct_plane_cos: float = 0.99
    min_search_views: int = 4


class _Eigen(NamedTuple):
    """The eigen-analysis of Ĥᵀ in the conditioned frame: H (4, 4) as given, Ht = (T H T⁻¹)ᵀ,
    the conditioning T (4, 4), eigenvalues lam (4,) and unit eigenvectors vecs (4, 4) of Ht."""

    H: np.ndarray
    Ht: np.ndarray
    T: np.ndarray
    lam: np.ndarray
    vecs: np.ndarray

    @classmethod
    def of(cls, H: np.ndarray, normalization: np.ndarray | None) -> _Eigen:
        T = np.eye(4) if normalization is None else normalization
        Hn = T @ H @ np.linalg.inv(T)
        Ht = Hn.T
        lam, vecs = np.linalg.eig(Ht)
        return cls(H, Ht, T, lam, vecs / np.linalg.norm(vecs, axis=0))


def plane_at_infinity_from_homography3d(
    H: np.ndarray,
    cameras: np.ndarray,
    *,
    points_at_infinity: np.ndarray | None = None,
    normalization: np.ndarray | None = None,
    intrinsics: str = "general",
    pair_points: np.ndarray | None = None,
    frame_points: np.ndarray | None = None,
    tolerances: PlaneTolerances = PlaneTolerances(),
) -> tuple[np.ndarray, dict]:
    """The plane at infinity (4,) as an eigenvector of Ĥ_Pᵀ, with the reasons for the choice.

    Parameters
    ----------
    H : (4, 4)
        Ĥ_P in the quasi-affine frame, sign-normalised
        (:func:`recon.homography3d.normalize_homography3d`).
    cameras : (M, 3, 4)
        Quasi-affine cameras, for the modulus check.
    points_at_infinity : (K, 4), optional
        Points known to be at infinity (vanishing points); the candidate through them wins.
    normalization : (4, 4), optional
        Similarity T conditioning the frame; the eigen-analysis is done on T H T⁻¹.
    intrinsics : str
        The intrinsics model of the absolute conic that tells close candidates apart (see
        :mod:`recon.metric`).
    pair_points : (P, 4), optional
        The paired points (both groups) in H's frame. With them the eigenspace test of
        ``tolerances.planar_tol`` is made in the affine frame of the chosen plane, conditioned
        by those points: singular values are not invariant under the projective change of
        frame, and a two-view quasi-affine frame can squash a screw motion's Jordan block below
        the tolerance.
    frame_points : (N, 4), optional
        All points of the quasi-affine frame. With them and ``min_search_views`` views or more,
        a chosen eigenvalue with a 3-D eigenspace (a pure reflection, as in a plane mirror, or a
        pure translation; for a reflection, one whose third direction noise has lifted so that
        it reads as 2-D) or a 2-D one (a planar motion, or a general affine map whose linear part
        has a real eigenvalue close to the plane at infinity's) is not refused: the plane at
        infinity is searched inside that eigenspace (a 2- or 1-parameter family of planes, the
        modulus constraint of M - 1 views over-determining it) for the plane that leaves every
        point on one side and best satisfies the modulus constraint of every view (rule
        ``eigenspace_modulus_search``). Refused as ambiguous when a second, distinct plane
        does almost as well.
    tolerances : PlaneTolerances

    Returns
    -------
    plane (4,), diagnostics dict with ``eigenvalues``, ``candidates``, ``rule``, ``modulus_residuals``.

    Raises
    ------
    ReconError
        ``no_positive_real_eigenvalue``, ``planar_motion``, ``plane_at_infinity_undetermined``
        or ``plane_at_infinity_ambiguous``.
    """
    eig = _Eigen.of(H, normalization)
    cands = _candidates(eig, tolerances)
    for c in cands:
        c["modulus_residuals"] = modulus_residuals(cameras, c["plane"])
        c["modulus"] = float(np.max(c["modulus_residuals"]))
        c["plane_n"] = unit_rows((np.linalg.inv(eig.T).T @ c["plane"])[None])[0]
    reps = _distinct_planes(cands, tolerances.same_plane_cos)
    chosen, rule, ambiguous = _choose(reps, eig.lam, cameras, points_at_infinity, intrinsics, tolerances)
    searched = _check_eigenspace(eig, chosen, cameras, ambiguous, points_at_infinity=points_at_infinity,
                                 pair_points=pair_points, frame_points=frame_points, intrinsics=intrinsics,
                                 tol=tolerances)
    if searched is not None:
        chosen = searched["chosen"]
        reps = reps + [chosen]
        rule = "eigenspace_modulus_search"
    diag = {
        "eigenvalues": [[float(l.real), float(l.imag)] for l in eig.lam],
        "candidates": [
            {
                "eigenvalue": c["eigenvalue"], "kind": c["kind"], "plane": c["plane"].tolist(),
                "modulus_residual": c["modulus"], "second_singular_ratio": c["sigma_ratio"],
                "chosen": c is chosen,
            }
            for c in reps
        ],
        "rule": rule,
        "modulus_residuals": chosen["modulus_residuals"].tolist(),
    }
    if searched is not None:
        diag["eigenspace_search"] = {"minima": searched["minima"]}
    return chosen["plane"], diag


def _candidates(eig: _Eigen, tol: PlaneTolerances) -> list[dict]:
    """The candidate planes: the eigenvectors of positive (near-)real eigenvalues, and of split
    double roots; refuses ``no_positive_real_eigenvalue`` when there is none."""
    lam, vecs, Ht, T = eig.lam, eig.vecs, eig.Ht, eig.T
    big = np.abs(lam).max()
    cands = []

    def candidate(value, kind, members):
        M_ = Ht - value * np.eye(4)
        _, s, Vt = np.linalg.svd(M_)
        plane_n = Vt[-1]
        plane = T.T @ plane_n  # planes map by T^T from the normalised frame back
        plane = plane / np.linalg.norm(plane)
        if plane[3] < 0:
            plane = -plane
        cands.append({
            "eigenvalue": float(value), "kind": kind, "members": members, "plane": plane,
            "sigma_ratio": float(s[-2] / s[0]), "residual": float(s[-1] / s[0]),
        })

    for k, l in enumerate(lam):
        if l.real > 0 and abs(l.imag) <= tol.near_real_tol * abs(l) and l.imag >= 0:
            candidate(l.real, "simple" if abs(l.imag) <= tol.imag_tol * abs(l) else "near_real", [k])
    for k in range(4):
        for m in range(k + 1, 4):
            a, b = lam[k], lam[m]
            close = abs(a - b) <= tol.pair_tol * big
            conj_or_real = abs(a.imag + b.imag) <= tol.imag_tol * big
            # A split defective root: a conjugate pair, or two reals with ~parallel eigenvectors
            # (two distinct close eigenvalues keep distinct eigenvectors and stay apart).
            split = abs(a.imag) > tol.imag_tol * abs(a) or abs(np.vdot(vecs[:, k], vecs[:, m])) > 0.95
            if close and conj_or_real and split and (a.real + b.real) > 0:
                candidate(0.5 * (a.real + b.real), "double", [k, m])
    if not cands:
        raise ReconError(
            "no_positive_real_eigenvalue",
            "The 3-D homography between the two groups has no positive real eigenvalue, so no plane "
            "at infinity fits: the correspondences are wrong or the groups are not related by an "
            "affine map.",
        )
    return cands


def _distinct_planes(cands: list[dict], same_plane_cos: float) -> list[dict]:
    """One candidate per distinct plane (a split double root gives near-copies): of each group,
    the one of least modulus residual, marked ``double_root`` when the group holds one."""
    groups: list[list[dict]] = []
    for c in sorted(cands, key=lambda c: c["modulus"]):
        for g in groups:
            if abs(g[0]["plane_n"] @ c["plane_n"]) > same_plane_cos:
                g.append(c)
                break
        else:
            groups.append([c])
    for g in groups:
        g[0]["double_root"] = any(c["kind"] == "double" for c in g)
    return [g[0] for g in groups]


def _choose(reps: list[dict], lam: np.ndarray, cameras: np.ndarray, points_at_infinity, intrinsics: str,
            tol: PlaneTolerances) -> tuple[dict, str, ReconError | None]:
    """The chosen candidate, the rule that chose it, and the refusal to raise if the chosen
    eigenvalue's eigenspace turns out to be a line (two candidates no rule tells apart)."""
    if points_at_infinity is not None and len(points_at_infinity) >= 1:
        V = unit_rows(points_at_infinity)
        fit = [float(np.max(np.abs(V @ c["plane"]))) for c in reps]
        return reps[int(np.argmin(fit))], "contains_points_at_infinity", None
    if len(reps) == 1:
        chosen = reps[0]
        return chosen, "defective_double_eigenvalue" if chosen["double_root"] else "unique_positive_real", None
    chosen = _similarity_distinct_modulus(reps, np.abs(lam))
    if chosen is not None:
        return chosen, "similarity_distinct_modulus", None
    return _by_modulus_constraint(reps, cameras, intrinsics, tol.distinct_plane_cos)


def _similarity_distinct_modulus(reps: list[dict], mods: np.ndarray) -> dict | None:
    """Proposition 2: for a similarity with s != 1 the plane's eigenvalue is the only one whose
    modulus differs from the other three's (cross-checked by the modulus constraint)."""
    best_mod = min(c["modulus"] for c in reps)
    for c in reps:
        if c["kind"] != "simple":
            continue
        k = c["members"][0]
        others = np.delete(mods, k)
        spread = (others.max() - others.min()) / others.mean()
        gap = abs(mods[k] - others.mean()) / others.mean()
        if spread < 0.02 and gap > 10 * max(spread, 1e-3) and c["modulus"] <= 2.0 * best_mod + 1e-9:
            return c
    return None


def _by_modulus_constraint(reps: list[dict], cameras: np.ndarray, intrinsics: str,
                           distinct_plane_cos: float) -> tuple[dict, str, ReconError | None]:
    """The candidate of least modulus residual; between two distinct planes about as good, the
    one a single absolute conic fits best, or (neither) a refusal to raise later."""
    order = np.argsort([c["modulus"] for c in reps])
    best, second = reps[order[0]], reps[order[1]]
    distinct = abs(best["plane_n"] @ second["plane_n"]) < distinct_plane_cos
    if not (distinct and second["modulus"] < 1.5 * best["modulus"]):
        return best, "modulus_constraint", None
    # Tie-break: one conic ω must fit every view at once, which is stronger than the per-view
    # modulus constraint.
    close = [c for c in reps if c["modulus"] < 1.5 * best["modulus"]]
    for c in close:
        c["conic"] = _conic_score(cameras, c["plane"], intrinsics)
    close.sort(key=lambda c: c["conic"])
    if close[1]["conic"] >= 2.0 * close[0]["conic"]:
        return close[0], "common_conic", None
    # raised after the eigenspace test unless the eigenvalue's eigenspace is 3-D (then searched)
    return best, "modulus_constraint", ReconError(
        "plane_at_infinity_ambiguous",
        f"{len(close)} eigenvectors of the 3-D homography could be the plane at infinity: "
        f"the modulus constraint (residuals {best['modulus']:.3g}, {second['modulus']:.3g}) "
        "and the fit of one absolute conic to all views do not single one out. Add views "
        "or pairs, or use two objects related by a more general map.",
    )


def _check_eigenspace(eig: _Eigen, chosen: dict, cameras: np.ndarray, ambiguous: ReconError | None, *,
                      points_at_infinity, pair_points, frame_points, intrinsics: str,
                      tol: PlaneTolerances) -> dict | None:
    """Refuse, never guess, when the chosen eigenvalue's eigenspace is more than a line; with
    enough views search it instead (the search's result, its ``chosen`` candidate among
    them, or None); raise ``ambiguous`` otherwise."""
    lam = eig.lam
    sv = _eigenspace_singular_values(eig.H, chosen, eig.Ht, pair_points)
    # A reflection's eigenvalues are (-1, 1, 1, 1) up to scale: with noise its 3-D eigenspace
    # can read as 2-D (one of its three small singular values lifts first): not a planar motion.
    real = np.abs(lam.imag) < 1e-3 * np.abs(lam)
    reflection = bool(np.any(real & (lam.real * chosen["eigenvalue"] < 0)))
    span = sv[2] / sv[0] if reflection else sv[1] / sv[0]
    planar_tol = tol.planar_tol
    # Only a multiple eigenvalue can have such an eigenspace: a simple one has a 1-D eigenspace
    # whatever the singular values of Ĥᵀ - λI say, and for a general affine A (not normal) those
    # can be small without any second eigenvector. A 2-D eigenspace (planar motion) needs another
    # eigenvalue within double_tol; a 3-D one or a reflection's, within pair_tol as before.
    near = int(np.sum(np.abs(lam - chosen["eigenvalue"]) <= (
        tol.pair_tol if reflection or sv[1] / sv[0] < planar_tol else tol.double_tol) * np.abs(lam).max()))
    multiple = near >= 2
    # the eigenspace's dimension when it is more than a line: 3 (reflection, translation), 2
    # (planar motion, or a real eigenvalue of the linear part close to the plane's)
    dim = 3 if span < planar_tol else 2 if sv[2] / sv[0] < planar_tol else 1
    if (multiple and points_at_infinity is None and dim > 1 and frame_points is not None
            and len(cameras) >= tol.min_search_views):
        searched = _search_eigenspace(eig.Ht, eig.T, chosen["eigenvalue"], cameras, frame_points, intrinsics,
                                      tol.same_plane_cos, dim=dim)
        searched["chosen"] = {
            "eigenvalue": chosen["eigenvalue"], "kind": "eigenspace", "plane": searched["plane"],
            "modulus": searched["modulus"], "sigma_ratio": float(sv[1] / sv[0]), "members": [],
            "modulus_residuals": modulus_residuals(cameras, searched["plane"]),
        }
        return searched
    # An eigenspace of two or three dimensions comes first: it is why two candidates tie (any
    # plane of it is fixed by Ĥ, and rounding picks which ones the eigenvectors give).
    if not (multiple and points_at_infinity is None and dim > 1):
        if ambiguous is not None:
            raise ambiguous
        return None
    if sv[1] / sv[0] < planar_tol:
        raise ReconError(
            "plane_at_infinity_undetermined",
            "The 3-D homography between the groups fixes a whole family of planes (its eigenvalue "
            f"{chosen['eigenvalue']:.3g} has a 3-D eigenspace): the groups differ by a pure translation "
            "or a pure mirror reflection, which leaves the plane at infinity undetermined by the "
            f"homography. With {tol.min_search_views} or more views recon searches that family with the "
            "modulus constraint; add views, or use objects related by a rotation as well.",
        )
    raise ReconError(
        "planar_motion",
        "The 3-D homography between the groups has a double eigenvalue with a two-dimensional "
        "eigenspace: the object moved in a plane (translation orthogonal to the rotation axis), so "
        "the plane at infinity is not determined by the homography (ZWH05 Prop. 2). With "
        f"{tol.min_search_views} or more views recon searches that pencil of planes with the modulus "
        "constraint; add views, or photograph a motion with a component along the rotation axis.",
    )


def _search_eigenspace(Ht, T, value, cameras, frame_points, intrinsics, same_plane_cos, dim: int = 3,
                       grid: int = 800, outlier_fraction: float = 0.01) -> dict:
    """The plane at infinity inside the ``dim``-D (2 or 3) eigenspace of Ĥᵀ at ``value``
    (normalised frame Ht, conditioning T): the points on one side (but ``outlier_fraction`` of
    them, wrong tracks triangulated behind a camera), least modulus residuals over all views."""
    from scipy.optimize import minimize

    E = np.linalg.svd(Ht - value * np.eye(4))[2][-dim:].T  # (4, dim) basis of the eigenspace
    X = frame_points[np.abs(frame_points[:, 3]) > 1e-12]

    def plane_of(c):
        p = T.T @ (E @ c)
        p = p / np.linalg.norm(p)
        return p if p[3] >= 0 else -p

    def cost(c):
        c = np.asarray(c, float)
        c = c / np.linalg.norm(c)
        p = plane_of(c)
        side = X @ p
        outside = min((side < 0).mean(), (side > 0).mean())
        if outside > outlier_fraction:  # the plane cuts the points: not quasi-affine
            return 1.0 + outside
        return float(np.mean(modulus_residuals(cameras, p) ** 2))

    k = np.arange(grid) + 0.5  # a half-circle or a Fibonacci half-sphere: c and -c are one plane
    if dim == 2:
        C = np.stack([np.cos(np.pi * k / grid), np.sin(np.pi * k / grid)], axis=1)
    else:
        z = k / grid
        phi = np.pi * (1 + 5**0.5) * k
        C = np.stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z], axis=1)
    costs = np.array([cost(c) for c in C])
    found = []
    for idx in np.argsort(costs)[:12]:
        if costs[idx] >= 1.0:
            break
        r = minimize(cost, C[idx], method="Nelder-Mead", options={"xatol": 1e-7, "fatol": 1e-12, "maxiter": 400})
        c = r.x / np.linalg.norm(r.x)
        p = plane_of(c)
        if all(abs(p @ q["plane"]) < same_plane_cos for q in found):
            found.append({"plane": p, "cost": float(r.fun)})
    if not found:
        raise ReconError(
            "plane_at_infinity_undetermined",
            "The 3-D homography fixes a whole family of planes (a pure reflection or translation, or a "
            "planar motion), and no plane of that family leaves every reconstructed point on one side: "
            "the data are inconsistent (outliers) or too few.",
        )
    found.sort(key=lambda f: f["cost"])
    best = found[0]
    if len(found) > 1 and found[1]["cost"] < 4.0 * best["cost"] + 1e-12:
        a, b = found[0], found[1]
        sa, sb = _conic_score(cameras, a["plane"], intrinsics), _conic_score(cameras, b["plane"], intrinsics)
        if min(sa, sb) * 2.0 > max(sa, sb):
            raise ReconError(
                "plane_at_infinity_ambiguous",
                "The 3-D homography fixes a whole family of planes (a pure reflection or translation, or a "
                f"planar motion) and two planes in it satisfy the modulus constraint about as well ({a['cost']:.3g}, "
                f"{b['cost']:.3g}): add views, or photograph objects related by a rotation as well.",
            )
        best = a if sa <= sb else b
    return {"plane": best["plane"], "modulus": float(np.sqrt(best["cost"])),
            "minima": [float(f["cost"]) for f in found[:4]]}


def _eigenspace_singular_values(H, chosen, Ht, pair_points) -> np.ndarray:
    """Singular values (4,) of Ĥᵀ - λI at the chosen eigenvalue, in the affine frame of the
    chosen plane conditioned by ``pair_points`` when they are given (else in Ht's frame)."""
    if pair_points is not None:
        p = chosen["plane"]
        X = pair_points
        # Q sends the plane to infinity: rows e1, e2, e3 and pᵀ; invertible when p[3] != 0
        if abs(p[3]) > 1e-6 * np.linalg.norm(p):
            Q = np.vstack([np.eye(4)[:3], p])
            Xa = X @ Q.T
            ok = np.abs(Xa[:, 3]) > 1e-9 * np.linalg.norm(Xa, axis=1)
            if ok.sum() >= 4:
                Ta = normalizing_transform_3d(Xa[ok, :3] / Xa[ok, 3:])
                G = Ta @ Q
                Ha = G @ H @ np.linalg.inv(G)
                Ha = Ha / Ha[3, 3]  # the plane at infinity's eigenvalue is now 1
                return np.linalg.svd(Ha.T - np.eye(4), compute_uv=False)
    return np.linalg.svd(Ht - chosen["eigenvalue"] * np.eye(4), compute_uv=False)


def _conic_score(cameras: np.ndarray, plane: np.ndarray, intrinsics: str) -> float:
    """How badly one ω fits the infinite homographies of a candidate plane; +1 if not PD."""
    omega, sv = iac_from_infinite_homographies(plane_induced_homographies(cameras, plane), intrinsics)
    pd = np.linalg.eigvalsh(omega).min() > 0
    return float(sv[-1] / sv[0]) + (0.0 if pd else 1.0)
