"""Affine stratum from affine point correspondences [ZWH05 §4].

Two groups of reconstructed points with Y_j = A X_j for an unknown 3-D affine map A are related
in the quasi-affine frame by a 4×4 homography Ĥ_P = μ H⁻¹ A H. Its transpose has the plane at
infinity π^qa as an eigenvector of a positive real eigenvalue (Proposition 1); which eigenvector
is settled by Propositions 2 and 3, by the modulus constraint on the induced infinite
homographies, or by points known to be at infinity.
"""

from __future__ import annotations

import logging

import numpy as np

from .bundle import projection_jacobian, schur_levenberg_marquardt
from .errors import ReconError
from .metric import iac_from_infinite_homographies
from .linalg import normalizing_transform_3d, null_vector, orthogonal_complement, project, ransac, unit_rows
from .projective import triangulate
from .types import AffineReconstruction, QuasiAffineReconstruction

log = logging.getLogger(__name__)


def homography3d_dlt(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Normalised DLT for the 4×4 homography with Y ≃ H X.

    Parameters
    ----------
    X, Y : (P, 4)
        Homogeneous points, P >= 5, not all on one plane.

    Returns
    -------
    H : (4, 4), unit Frobenius norm.
    """
    pts = np.vstack([X, Y])
    fin = np.abs(pts[:, 3]) > 1e-9 * np.linalg.norm(pts, axis=1)
    T = normalizing_transform_3d(pts[fin, :3] / pts[fin, 3:]) if fin.sum() >= 2 else np.eye(4)
    Xn = unit_rows(X @ T.T)
    Yn = unit_rows(Y @ T.T)
    P = len(X)
    l = np.argmax(np.abs(Yn), axis=1)
    rows = []
    for k in range(4):
        use = l != k
        if not use.any():
            continue
        r = np.zeros((P, 16))
        ar = np.arange(P)
        # Y_l (H X)_k - Y_k (H X)_l = 0
        r[:, 4 * k : 4 * k + 4] = Yn[ar, l][:, None] * Xn
        for ll in range(4):
            sel = use & (l == ll)
            r[sel, 4 * ll : 4 * ll + 4] -= Yn[sel, k][:, None] * Xn[sel]
        rows.append(r[use])
    Hn = null_vector(np.vstack(rows)).reshape(4, 4)
    H = np.linalg.inv(T) @ Hn @ T
    return H / np.linalg.norm(H)


def _pair_cameras(H: np.ndarray, cameras: np.ndarray) -> np.ndarray:
    """Cameras (2M, 3, 4) seeing a pair's point X directly and through H: [P_m; P_m H]."""
    return np.concatenate([cameras, cameras @ H], axis=0)


def triangulate_pairs(H: np.ndarray, cameras: np.ndarray, obs_x: np.ndarray, obs_y: np.ndarray) -> np.ndarray:
    """One point X̂_p (P, 4) per pair, from its x observations and its y = H X observations."""
    return triangulate(_pair_cameras(H, cameras), np.concatenate([obs_x, obs_y], axis=0))


def pair_reprojection_errors(
    H: np.ndarray, cameras: np.ndarray, obs_x: np.ndarray, obs_y: np.ndarray,
    points: np.ndarray | None = None,
) -> np.ndarray:
    """Per-pair RMS reprojection error (P,) when Y = H X holds exactly.

    Each pair is triangulated as one point seen in 2M views (its x observations through P_m, its
    y observations through P_m H), and the error is the RMS of its reprojections: a consistent
    score whatever the conditioning of H (unlike the transfer error, which H⁻¹ can magnify).

    Parameters
    ----------
    H : (4, 4) with Y ≃ H X
    cameras : (M, 3, 4)
    obs_x, obs_y : (M, P, 2) observations of the pairs' two points, NaN where not seen
    points : (P, 4), optional
        The pairs' points; triangulated when not given.
    """
    if points is None:
        points = triangulate_pairs(H, cameras, obs_x, obs_y)
    obs = np.concatenate([obs_x, obs_y], axis=0)
    err = project(_pair_cameras(H, cameras), points) - obs
    e2 = np.sum(err**2, axis=-1)
    seen = np.isfinite(e2)
    return np.sqrt(np.where(seen, e2, 0.0).sum(0) / np.maximum(seen.sum(0), 1))


def homography3d_ransac(
    X: np.ndarray, Y: np.ndarray, cameras: np.ndarray, obs_x: np.ndarray, obs_y: np.ndarray,
    threshold: float, rng: np.random.Generator, *, confidence: float = 0.999,
    max_iterations: int = 1000, coplanar_tol: float = 0.05, min_iterations: int | None = None,
    frame_points: np.ndarray | None = None, local_refits: int = 4, similarity: bool = False,
    similarity_tol: float = 1.5,
) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC over 5-pair samples scored by :func:`pair_reprojection_errors`.

    With two views a pair's four image points leave only one constraint on Ĥ, so a wrong
    (near-singular) Ĥ can gather a large consensus early: ``min_iterations`` (default 300
    with two views, 0 otherwise) keeps sampling past it.

    Samples whose points of the first group are nearly coplanar (third singular value of the
    centred points below ``coplanar_tol`` of the first) are skipped: on one face of an object
    any 3-D map of that plane would do, and the largest consensus would be that face alone.

    Parameters
    ----------
    X, Y : (P, 4) the pairs' reconstructed points
    cameras : (M, 3, 4)
    obs_x, obs_y : (M, P, 2)
    threshold : float, in the units of the observations
    frame_points : (N, 4), optional
        All the reconstruction's points: coplanarity of a sample is judged after whitening by
        their spread, which undoes a projective frame's squashing of depth (two views) while a
        truly flat sample stays flat.
    local_refits : int
        LO-RANSAC refits of each new best Ĥ (:func:`recon.linalg.ransac`): a 5-pair DLT is an
        exact fit, far off when the sample is thin, and its consensus alone undercounts.
    similarity : bool
        A is a similarity, reflection or rigid motion: its eigenvalues, which Ĥ shares up to
        scale in any frame (Ĥ = μ H⁻¹ A H), have moduli (1, s, s, s). An Ĥ (after its local
        refits) with no three eigenvalue moduli within a factor ``similarity_tol`` of each
        other is never kept.

    Returns
    -------
    H (4, 4) fitted by DLT on the inliers, inliers (P,) bool
    """
    fin = np.abs(X[:, 3]) > 1e-9 * np.linalg.norm(X, axis=1)
    X3 = np.where(fin[:, None], X[:, :3] / np.where(fin, X[:, 3], 1.0)[:, None], 0.0)
    if frame_points is not None:
        F = frame_points[np.abs(frame_points[:, 3]) > 1e-9 * np.linalg.norm(frame_points, axis=1)]
        if len(F) >= 4:
            F3 = F[:, :3] / F[:, 3:]
            w, V = np.linalg.eigh(np.cov(F3.T))
            X3 = X3 @ V / np.sqrt(np.maximum(w, 1e-12 * w.max()))

    def fit(sel):
        sel = np.asarray(sel)
        if sel.dtype == bool:
            sel = np.flatnonzero(sel)
        if len(sel) == 5 and fin[sel].sum() >= 4:
            P = X3[sel[fin[sel]]]
            sv = np.linalg.svd(P - P.mean(0), compute_uv=False)
            if sv[2] < coplanar_tol * sv[0]:
                return None  # a coplanar sample fits any map of its plane: degenerate
        H = homography3d_dlt(X[sel], Y[sel])
        return None if abs(np.linalg.det(H)) < 1e-12 else H  # unit-norm H: a degenerate sample

    if min_iterations is None:
        min_iterations = 300 if len(cameras) == 2 else 0
    return ransac(
        len(X), 5, fit, lambda H: pair_reprojection_errors(H, cameras, obs_x, obs_y), threshold, rng,
        confidence=confidence, max_iterations=max_iterations, min_iterations=min_iterations,
        local_refits=local_refits, accept=(lambda H: _similarity_like(H, similarity_tol)) if similarity else None,
    )


def _similarity_like(H: np.ndarray, tol: float) -> bool:
    """Three of the eigenvalue moduli of H (4, 4) within a factor ``tol`` of each other."""
    mods = np.sort(np.abs(np.linalg.eigvals(H)))
    return bool(min(mods[2] / max(mods[0], 1e-300), mods[3] / max(mods[1], 1e-300)) <= tol)


def refine_homography3d(
    H: np.ndarray, cameras: np.ndarray, obs_x: np.ndarray, obs_y: np.ndarray,
    *, max_iterations: int = 50,
) -> np.ndarray:
    """Gold-standard Ĥ_P: minimise the pairs' reprojection error over H and one point per pair.

    The cameras stay fixed; H moves on the sphere (15 d.o.f.) and the pair points with it, by
    the Schur-complement Levenberg–Marquardt of :mod:`recon.bundle`.

    Parameters
    ----------
    H : (4, 4) initial homography
    cameras : (M, 3, 4)
    obs_x, obs_y : (M, P, 2)

    Returns
    -------
    H (4, 4), unit Frobenius norm
    """
    M = cameras.shape[0]
    obs = np.concatenate([obs_x, obs_y], axis=0)
    mask = np.all(np.isfinite(obs), axis=-1)
    obs0 = np.where(mask[..., None], obs, 0.0)
    H0 = H / np.linalg.norm(H)
    X0 = triangulate_pairs(H0, cameras, obs_x, obs_y)

    def evaluate(Hc, X, jac):
        cams = _pair_cameras(Hc, cameras)
        x = np.einsum("sij,nj->sni", cams, X)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = x[..., :2] / x[..., 2:3] - obs0
        ok = mask & np.isfinite(r).all(-1)
        r = np.where(ok[..., None], r, 0.0)
        if not jac:
            return r, None, None, ok
        Jp = projection_jacobian(np.where(ok[..., None], x, 1.0))
        UH = orthogonal_complement(Hc.reshape(1, 16))[0].reshape(4, 4, 15)
        # d(P H X)/dH_rc = P[:, r] X_c, for the through-H slots only
        dx = np.einsum("mir,nc,rck->mnik", cameras, X, UH)
        A = np.zeros(x.shape[:2] + (2, 15))
        A[M:] = Jp[M:] @ dx
        Bp = orthogonal_complement(X)
        B = Jp @ np.einsum("src,ncd->snrd", cams, Bp)
        return r, A, B, ok

    def update(Hc, X, dh, dX):
        UH = orthogonal_complement(Hc.reshape(1, 16))[0]
        Hn = unit_rows((Hc.reshape(16) + UH @ dh)[None])[0].reshape(4, 4)
        Xn = unit_rows(X + np.einsum("ncd,nd->nc", orthogonal_complement(X), dX))
        return Hn, Xn

    slot_index = np.full((2 * M, 15), -1)
    slot_index[M:] = np.arange(15)
    res = schur_levenberg_marquardt(evaluate, update, H0, X0, slot_index, 15, max_iterations=max_iterations)
    return res.theta


def normalize_homography3d(H: np.ndarray, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Ĥ_P: scale and sign of H with (Ĥ X̂_j)_4 = Ŷ_j4 = 1 for the median finite pair.

    ``X``, ``Y`` (P, 4) are hat-normalised finite points (last entry 1). The sign fixed this
    way decides which eigenvalues count as positive (DESIGN.md §7).
    """
    w = (X @ H.T)[:, 3] / Y[:, 3]
    return H / np.median(w)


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


def plane_at_infinity_from_homography3d(
    H: np.ndarray,
    cameras: np.ndarray,
    *,
    points_at_infinity: np.ndarray | None = None,
    normalization: np.ndarray | None = None,
    imag_tol: float = 1e-3,
    near_real_tol: float = 0.25,
    pair_tol: float = 0.25,
    planar_tol: float = 1e-2,
    same_plane_cos: float = 0.999,
    distinct_plane_cos: float = 0.99,
    intrinsics: str = "general",
    pair_points: np.ndarray | None = None,
    frame_points: np.ndarray | None = None,
    min_search_views: int = 4,
) -> tuple[np.ndarray, dict]:
    """The plane at infinity (4,) as an eigenvector of Ĥ_Pᵀ, with the reasons for the choice.

    Parameters
    ----------
    H : (4, 4)
        Ĥ_P in the quasi-affine frame, sign-normalised (:func:`normalize_homography3d`).
    cameras : (M, 3, 4)
        Quasi-affine cameras, for the modulus check.
    points_at_infinity : (K, 4), optional
        Points known to be at infinity (vanishing points); the candidate through them wins.
    normalization : (4, 4), optional
        Similarity T conditioning the frame; the eigen-analysis is done on T H T⁻¹.
    imag_tol : float
        An eigenvalue is real when |Im λ| <= imag_tol |λ|.
    near_real_tol : float
        Eigenvalues with |Im λ| <= near_real_tol |λ| and Re λ > 0 are candidates too (noise turns
        a double real root into a complex pair); the modulus constraint arbitrates.
    pair_tol : float
        Two eigenvalues closer than pair_tol · max|λ| are treated as one split double
        eigenvalue (Euclidean motion; DESIGN.md Lemma).
    planar_tol : float
        At the chosen λ, a third (second) singular value of Ĥᵀ - λI below planar_tol times the
        largest means a 2-D (3-D) eigenspace: planar motion (pure translation or mirror). On the
        paper's scene, planar motion gives <= 0.004 up to 1.5 px noise and motion with a
        translation at least 0.3 along the axis >= 0.066.
        With ``pair_points`` the test is made in the affine frame of the chosen plane,
        conditioned by those points: singular values are not invariant under the projective
        change of frame, and a two-view quasi-affine frame can squash a screw motion's Jordan
        block below the tolerance.
    pair_points : (P, 4), optional
        The paired points (both groups) in H's frame, for the test above.
    frame_points : (N, 4), optional
        All points of the quasi-affine frame. With them and ``min_search_views`` views or more,
        a chosen eigenvalue with a 3-D eigenspace (a pure reflection, as in a plane mirror, or a
        pure translation; for a reflection, one whose third direction noise has lifted so that
        it reads as 2-D) is not refused: the plane at infinity is searched inside that
        eigenspace (a 2-parameter family) for the plane that leaves every point on one side
        and best satisfies the modulus constraint of every view (rule
        ``eigenspace_modulus_search``). Refused as ambiguous when a second, distinct plane
        does almost as well.
    same_plane_cos : float
        Candidates whose planes (in the conditioned frame) have |cos| above this are one.
    distinct_plane_cos : float
        Two candidates with similar modulus residuals are only ambiguous when their planes
        differ more than this; they are then told apart by how well one image of the absolute
        conic fits all views (under the ``intrinsics`` model, see :mod:`recon.metric`).

    Returns
    -------
    plane (4,), diagnostics dict with ``eigenvalues``, ``candidates``, ``rule``, ``modulus_residuals``.

    Raises
    ------
    ReconError
        ``no_positive_real_eigenvalue``, ``planar_motion``, ``plane_at_infinity_undetermined``
        or ``plane_at_infinity_ambiguous``.
    """
    T = np.eye(4) if normalization is None else normalization
    Hn = T @ H @ np.linalg.inv(T)
    Ht = Hn.T
    lam, vecs = np.linalg.eig(Ht)
    vecs = vecs / np.linalg.norm(vecs, axis=0)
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
        if l.real > 0 and abs(l.imag) <= near_real_tol * abs(l) and l.imag >= 0:
            candidate(l.real, "simple" if abs(l.imag) <= imag_tol * abs(l) else "near_real", [k])
    for k in range(4):
        for m in range(k + 1, 4):
            a, b = lam[k], lam[m]
            close = abs(a - b) <= pair_tol * big
            conj_or_real = abs(a.imag + b.imag) <= imag_tol * big
            # A split defective root: a conjugate pair, or two reals with ~parallel eigenvectors
            # (two distinct close eigenvalues keep distinct eigenvectors and stay apart).
            split = abs(a.imag) > imag_tol * abs(a) or abs(np.vdot(vecs[:, k], vecs[:, m])) > 0.95
            if close and conj_or_real and split and (a.real + b.real) > 0:
                candidate(0.5 * (a.real + b.real), "double", [k, m])
    if not cands:
        raise ReconError(
            "no_positive_real_eigenvalue",
            "The 3-D homography between the two groups has no positive real eigenvalue, so no plane "
            "at infinity fits: the correspondences are wrong or the groups are not related by an "
            "affine map.",
        )
    for c in cands:
        c["modulus_residuals"] = modulus_residuals(cameras, c["plane"])
        c["modulus"] = float(np.max(c["modulus_residuals"]))
        c["plane_n"] = unit_rows((np.linalg.inv(T).T @ c["plane"])[None])[0]
    # Group candidates that are one plane (a split double root gives near-copies).
    groups: list[list[dict]] = []
    for c in sorted(cands, key=lambda c: c["modulus"]):
        for g in groups:
            if abs(g[0]["plane_n"] @ c["plane_n"]) > same_plane_cos:
                g.append(c)
                break
        else:
            groups.append([c])
    reps = [g[0] for g in groups]  # each group sorted by modulus residual: its best member
    for g in groups:
        g[0]["double_root"] = any(c["kind"] == "double" for c in g)
    mods = np.abs(lam)
    rule = None
    ambiguous = None
    if points_at_infinity is not None and len(points_at_infinity) >= 1:
        V = unit_rows(points_at_infinity)
        fit = [float(np.max(np.abs(V @ c["plane"]))) for c in reps]
        chosen = reps[int(np.argmin(fit))]
        rule = "contains_points_at_infinity"
    elif len(reps) == 1:
        chosen = reps[0]
        rule = "defective_double_eigenvalue" if chosen["double_root"] else "unique_positive_real"
    else:
        # Proposition 2: for a similarity with s != 1 the plane's eigenvalue is the only one
        # whose modulus differs from the other three's (cross-checked by the modulus constraint).
        chosen = None
        best_mod = min(c["modulus"] for c in reps)
        for c in reps:
            if c["kind"] != "simple":
                continue
            k = c["members"][0]
            others = np.delete(mods, k)
            spread = (others.max() - others.min()) / others.mean()
            gap = abs(mods[k] - others.mean()) / others.mean()
            if spread < 0.02 and gap > 10 * max(spread, 1e-3) and c["modulus"] <= 2.0 * best_mod + 1e-9:
                chosen, rule = c, "similarity_distinct_modulus"
                break
        if chosen is None:
            order = np.argsort([c["modulus"] for c in reps])
            best, second = reps[order[0]], reps[order[1]]
            rule = "modulus_constraint"
            distinct = abs(best["plane_n"] @ second["plane_n"]) < distinct_plane_cos
            if distinct and second["modulus"] < 1.5 * best["modulus"]:
                # Tie-break: one conic ω must fit every view at once, which is stronger than
                # the per-view modulus constraint.
                close = [c for c in reps if c["modulus"] < 1.5 * best["modulus"]]
                for c in close:
                    c["conic"] = _conic_score(cameras, c["plane"], intrinsics)
                close.sort(key=lambda c: c["conic"])
                if close[1]["conic"] < 2.0 * close[0]["conic"]:
                    # raised below unless the eigenvalue's eigenspace is 3-D (then searched)
                    ambiguous = ReconError(
                        "plane_at_infinity_ambiguous",
                        f"{len(close)} eigenvectors of the 3-D homography could be the plane at infinity: "
                        f"the modulus constraint (residuals {best['modulus']:.3g}, {second['modulus']:.3g}) "
                        "and the fit of one absolute conic to all views do not single one out. Add views "
                        "or pairs, or use two objects related by a more general map.",
                    )
                else:
                    best, rule = close[0], "common_conic"
            chosen = best
    # Refuse, never guess, when the chosen eigenvalue's eigenspace is more than a line. Only a
    # multiple eigenvalue can have such an eigenspace: a simple one (no other eigenvalue within
    # pair_tol of it) has a 1-D eigenspace whatever the singular values of Ĥᵀ - λI say, and for
    # a general affine A (not normal) those can be small without any second eigenvector.
    multiple = int(np.sum(np.abs(lam - chosen["eigenvalue"]) <= pair_tol * big)) >= 2
    sv = _eigenspace_singular_values(H, chosen, Ht, pair_points)
    # A reflection's eigenvalues are (-1, 1, 1, 1) up to scale: with noise its 3-D eigenspace
    # can read as 2-D (one of its three small singular values lifts first): not a planar motion.
    real = np.abs(lam.imag) < 1e-3 * np.abs(lam)
    reflection = bool(np.any(real & (lam.real * chosen["eigenvalue"] < 0)))
    span = sv[2] / sv[0] if reflection else sv[1] / sv[0]
    searched = None
    if (multiple and points_at_infinity is None and span < planar_tol and frame_points is not None
            and len(cameras) >= min_search_views):
        searched = _search_eigenspace(Ht, T, chosen["eigenvalue"], cameras, frame_points, intrinsics,
                                      same_plane_cos)
        chosen = {"eigenvalue": chosen["eigenvalue"], "kind": "eigenspace", "plane": searched["plane"],
                  "modulus": searched["modulus"], "sigma_ratio": float(sv[1] / sv[0]), "members": [],
                  "modulus_residuals": modulus_residuals(cameras, searched["plane"])}
        reps = reps + [chosen]
        rule = "eigenspace_modulus_search"
    elif ambiguous is not None:
        raise ambiguous
    elif multiple and points_at_infinity is None and sv[1] / sv[0] < planar_tol:
        raise ReconError(
            "plane_at_infinity_undetermined",
            "The 3-D homography between the groups fixes a whole family of planes (its eigenvalue "
            f"{chosen['eigenvalue']:.3g} has a 3-D eigenspace): the groups differ by a pure translation "
            "or a pure mirror reflection, which leaves the plane at infinity undetermined by the "
            f"homography. With {min_search_views} or more views recon searches that family with the "
            "modulus constraint; add views, or use objects related by a rotation as well.",
        )
    if multiple and points_at_infinity is None and searched is None and sv[2] / sv[0] < planar_tol:
        raise ReconError(
            "planar_motion",
            "The 3-D homography between the groups has a double eigenvalue with a two-dimensional "
            "eigenspace: the object moved in a plane (translation orthogonal to the rotation axis), so "
            "the plane at infinity is not determined (ZWH05 Prop. 2). Photograph a motion with a "
            "component along the rotation axis.",
        )
    diag = {
        "eigenvalues": [[float(l.real), float(l.imag)] for l in lam],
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


def _search_eigenspace(Ht, T, value, cameras, frame_points, intrinsics, same_plane_cos,
                       grid: int = 800, outlier_fraction: float = 0.01) -> dict:
    """The plane at infinity inside the 3-D eigenspace of Ĥᵀ at ``value`` (normalised frame Ht,
    conditioning T): the points on one side (but ``outlier_fraction`` of them, wrong tracks
    triangulated behind a camera), least modulus residuals over all views."""
    from scipy.optimize import minimize

    E = np.linalg.svd(Ht - value * np.eye(4))[2][-3:].T  # (4, 3) basis of the eigenspace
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

    k = np.arange(grid) + 0.5  # a Fibonacci half-sphere: c and -c are one plane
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
            "The 3-D homography fixes a whole family of planes (a pure reflection or translation), and "
            "no plane of that family leaves every reconstructed point on one side: the data are "
            "inconsistent (outliers) or too few.",
        )
    found.sort(key=lambda f: f["cost"])
    best = found[0]
    if len(found) > 1 and found[1]["cost"] < 4.0 * best["cost"] + 1e-12:
        a, b = found[0], found[1]
        sa, sb = _conic_score(cameras, a["plane"], intrinsics), _conic_score(cameras, b["plane"], intrinsics)
        if min(sa, sb) * 2.0 > max(sa, sb):
            raise ReconError(
                "plane_at_infinity_ambiguous",
                "The 3-D homography fixes a whole family of planes (a pure reflection or translation) and "
                f"two planes in it satisfy the modulus constraint about as well ({a['cost']:.3g}, "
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


def affine_from_quasi_affine(
    rec: QuasiAffineReconstruction,
    observations: np.ndarray,
    correspondences: np.ndarray,
    *,
    at_infinity: np.ndarray | None = None,
    rng: np.random.Generator,
    pair_threshold: float = 3.0,
    intrinsics: str = "general",
    max_refine_pairs: int = 2000,
    similarity: bool = False,
) -> tuple[AffineReconstruction, dict]:
    """Affine reconstruction from affine point correspondences.

    Parameters
    ----------
    rec : QuasiAffineReconstruction
    observations : (M, N, 2) pixels, NaN where not seen
    correspondences : (P, 2) int, rows (i, j) with Y_j = A X_i
    at_infinity : (N,) bool, optional
    rng : numpy Generator, for the RANSAC
    pair_threshold : float
        Inlier threshold (pixels) on each pair's reprojection RMS when Y = Ĥ X is imposed.
    intrinsics : str
        The intrinsics model, for telling candidate planes apart.
    max_refine_pairs : int
        Ĥ_P is refined on at most this many inlier pairs (a seeded random subset).
    similarity : bool
        A is a similarity, reflection or rigid motion (see :func:`homography3d_ransac`).

    Returns
    -------
    AffineReconstruction, diagnostics dict
        ``inliers`` (P,) marks the correspondences Ĥ was fitted on; pairs one static point
        explains (``num_same_point_pairs``) are not among them.
    """
    N = rec.points.shape[0]
    inf = np.zeros(N, bool) if at_infinity is None else np.asarray(at_infinity, bool)
    T2 = rec.normalized_from_pixel
    s = T2[0, 0]
    obs_n = observations * s + T2[:2, 2]
    cams = rec.cameras
    thr = pair_threshold * s
    # A pair that one static point explains (Y = X) is the same scene point twice (a track
    # split between the two labelled regions), not an affine correspondence.
    i, j = correspondences[:, 0], correspondences[:, 1]
    finite_pair = ~inf[i] & ~inf[j]
    same = finite_pair & (pair_reprojection_errors(np.eye(4), cams, obs_n[:, i], obs_n[:, j]) < thr)
    # a side seen in fewer than two views (its observations dropped as outliers) cannot tell a
    # static point from a pair, nor place one: such pairs are left out too, and not counted as
    # static points
    unseen = (np.isfinite(obs_n[:, i, 0]).sum(0) < 2) | (np.isfinite(obs_n[:, j, 0]).sum(0) < 2)
    same &= ~unseen
    kept = np.flatnonzero(~same & ~unseen)
    correspondences = correspondences[kept]
    i, j = correspondences[:, 0], correspondences[:, 1]
    if len(correspondences) < 5:
        raise ReconError(
            "too_few_correspondences",
            f"{len(correspondences)} pairs are left once {int(same.sum())} pairs of one static point "
            f"(the same scene point in both regions) and {int(unseen.sum())} with a side seen in fewer than two "
            "views are removed; at least 5 are needed.",
        )
    X, Y = rec.points[i], rec.points[j]
    _refuse_coplanar_group(obs_n, i, j, ~inf[i] & ~inf[j], thr)  # all on one plane: no sample can do
    if len(correspondences) > 5:
        H, inl = homography3d_ransac(X, Y, cams, obs_n[:, i], obs_n[:, j], thr, rng, frame_points=rec.points,
                                     similarity=similarity)
    else:
        H, inl = homography3d_dlt(X, Y), np.ones(len(correspondences), bool)
    if inl.sum() < 5:
        raise ReconError(
            "too_few_correspondences",
            f"Only {int(inl.sum())} of {len(correspondences)} pairs agree on one 3-D homography; at "
            "least 5 are needed. Check the pairs or add more.",
        )
    fin_pairs = inl & ~inf[i] & ~inf[j]
    _check_not_coplanar(X[fin_pairs], Y[fin_pairs])
    _refuse_coplanar_group(obs_n, i, j, fin_pairs, thr)  # the inliers alone
    if inl.sum() > 5:
        # The plane at infinity needs a good Ĥ, not the last digit: refine on at most
        # max_refine_pairs inliers (the metric bundle adjustment later uses every pair).
        use = np.flatnonzero(inl)
        if len(use) > max_refine_pairs:
            use = np.sort(rng.choice(use, max_refine_pairs, replace=False))
        H = refine_homography3d(H, cams, obs_n[:, i[use]], obs_n[:, j[use]])
    if fin_pairs.sum() == 0:
        raise ReconError("too_few_correspondences", "No pair of finite points to fix the homography's sign.")
    H = normalize_homography3d(H, X[fin_pairs], Y[fin_pairs])
    # The eigen-analysis runs in the frame of the paired points themselves: normalised by the
    # whole scene (a large table around a small moved object), a screw motion's Jordan block
    # shrinks below planar_tol and reads as a planar motion.
    fin_pts = np.vstack([X[fin_pairs], Y[fin_pairs]])
    T3 = normalizing_transform_3d(fin_pts[:, :3] / fin_pts[:, 3:])
    plane, diag = plane_at_infinity_from_homography3d(
        H, cams, points_at_infinity=rec.points[inf] if inf.any() else None, normalization=T3,
        intrinsics=intrinsics, pair_points=fin_pts, frame_points=rec.points[~inf],
    )
    if abs(plane[3]) < 1e-9:
        raise ReconError(
            "plane_at_infinity_through_camera",
            "The plane at infinity found passes through the first camera's centre: the data are inconsistent.",
        )
    a = plane[:3] / plane[3]
    H_a = np.eye(4)
    H_a[3, :3] = a
    cams_a = cams @ np.linalg.inv(H_a)
    X_a = rec.points @ H_a.T
    finite = ~inf
    X_a[finite] = X_a[finite] / X_a[finite, 3:]
    X_a[inf, 3] = 0.0
    X_a[inf] = unit_rows(X_a[inf]) if inf.any() else X_a[inf]
    diag["num_inliers"] = int(inl.sum())
    diag["num_correspondences"] = int(len(same))
    diag["num_same_point_pairs"] = int(same.sum())
    diag["num_pairs_unseen"] = int(unseen.sum())
    out = AffineReconstruction(
        cameras=cams_a,
        points=X_a,
        normalized_from_pixel=T2,
        affine_from_quasi_affine=H_a,
        plane_at_infinity=plane,
        homography=H,
        inliers=np.isin(np.arange(len(same)), kept[inl]),
    )
    return out, diag


def _refuse_coplanar_group(obs_n: np.ndarray, i: np.ndarray, j: np.ndarray, use: np.ndarray, threshold: float) -> None:
    """Raise ``coplanar_group`` when the pairs ``use`` (P,) bool of (i, j) have either group's
    points on one plane in the images (:func:`_coplanar_in_images` of obs_n (M, N, 2))."""
    for name, cols in (("first (A)", i[use]), ("second (B)", j[use])):
        if _coplanar_in_images(obs_n[:, cols], threshold):
            raise ReconError(
                "coplanar_group",
                f"The {int(use.sum())} pairs' points of the {name} group lie on one plane (one homography "
                "maps them between the images): a planar object such as a chessboard or a wall does not "
                "determine the 3-D map between the groups. Photograph an object with depth, or add pairs on "
                "another face of it.",
            )


def _coplanar_in_images(obs: np.ndarray, threshold: float, *, min_points: int = 8,
                        min_off_plane: int = 6) -> bool:
    """True when, in every pair of views sharing ``min_points`` of the points (M, P, 2), one
    homography maps all but fewer than ``min_off_plane`` of them (within ``threshold``): the
    points lie on one plane, whatever the frame of their reconstruction. One view pair that
    shows enough points off the plane is evidence enough against it."""
    import cv2

    seen = np.isfinite(obs[..., 0])
    tested = False
    for a in range(len(obs)):
        for b in range(a + 1, len(obs)):
            both = seen[a] & seen[b]
            if both.sum() < min_points:
                continue
            H, mask = cv2.findHomography(obs[a, both].astype(np.float64), obs[b, both].astype(np.float64),
                                         cv2.RANSAC, threshold, maxIters=2000, confidence=0.999)
            if H is None or both.sum() - mask.sum() >= min_off_plane:
                return False
            tested = True
    return tested


def _check_not_coplanar(X: np.ndarray, Y: np.ndarray) -> None:
    """Raise ``coplanar_group`` when either group's finite points (P, 4) lie on one plane."""
    for name, G in (("first (X)", X), ("second (Y)", Y)):
        if len(G) < 4:
            continue
        P = G[:, :3] / G[:, 3:]
        c = P - P.mean(0)
        s = np.linalg.svd(c, compute_uv=False)
        if s[2] < 1e-4 * s[0]:
            raise ReconError(
                "coplanar_group",
                f"The {name} group's points lie on one plane, so the 3-D homography between the groups "
                "is not determined; add pairs off that plane (another face of the object).",
            )
