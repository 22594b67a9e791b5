"""The consensus search and per-plane tests of :func:`recon.homography.find_moving_planes`.

Which planes of two views stayed put: a consensus of planes that share one static family
H_∞ + e a_pᵀ (WH02 Prop. 5), grown from sampled triples by a forward search, every plane tested
against it by the likelihood ratio of :mod:`recon.plane_family`'s fits, and consensuses of one
size ranked by the likelihood of the split they make. The model and the test's degrees of
freedom are derived in :func:`recon.homography.find_moving_planes`; points here are normalised
(:func:`recon.plane_family.common_normalization`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.special import chdtrc, fdtrc

from .errors import ReconError
from .linalg import homogeneous
from .plane_family import (
    FamilyFit,
    fit_static_family,
    plane_vector_from_points,
    residual_beyond_homography,
    sampson_residuals,
    static_family_from_points,
)
from .projective import sampson_distance

#: Iterations allowed to each sampled triple's family in the search: it only ranks the
#: planes, the consensus is refitted to convergence.
_SAMPLE_NFEV = 10


def sampled_families(pairs_n, rng, max_samples, starts):
    """The ``starts`` best (triple, :class:`FamilyFit`) of triples of planes (all triples, or
    ``max_samples`` drawn), each triple's family fitted to it alone and scored by least trimmed
    squares: the sum of the ⌊k/2⌋ + 1 smallest mean squared epipolar errors of the planes, a
    rank that needs no σ and ignores up to half the planes."""
    k = len(pairs_n)
    h = k // 2 + 1
    triples = list(itertools.combinations(range(k), 3))
    if len(triples) > max_samples:
        triples = [triples[i] for i in np.sort(rng.choice(len(triples), max_samples, replace=False))]
    scored = []
    for tr in triples:
        sub = [pairs_n[p] for p in tr]
        fit = fit_static_family(sub, *static_family_from_points(sub), max_nfev=_SAMPLE_NFEV)
        F = fit.fundamental()
        err = np.array([np.mean(sampson_distance(F, x1, x2) ** 2) for x1, x2 in pairs_n])
        if np.isfinite(err).all():
            scored.append((float(np.sum(np.sort(err)[:h])), tr, fit))
    if not scored:
        raise ReconError("no_static_family", "No three planes define a camera motion.")
    scored.sort(key=lambda t: t[0])
    return [(tr, fit) for _, tr, fit in scored[:starts]]


class Judge:
    """The tests of :func:`recon.homography.find_moving_planes` on normalised pairs (common scale ``s``)."""

    def __init__(self, pairs_n, sizes, s, sigma, level):
        self.pairs_n, self.sizes, self.s, self.sigma, self.level = pairs_n, sizes, s, sigma, level

    def _refit(self, planes, start: FamilyFit, a) -> FamilyFit:
        return fit_static_family([self.pairs_n[p] for p in planes], start.H0, start.e, a)

    def _verdict(self, q, with_q: FamilyFit, row, rss_without, rest):
        """(p-value, statistic, σ px, its dof) of plane q from the family fitted with it
        (q's a_p in ``row`` of it) and the minimum ``rss_without`` of the rest."""
        x1, x2 = self.pairs_n[q]
        own = residual_beyond_homography(with_q.H0 + np.outer(with_q.e, with_q.a[row]), x1, x2)
        # px²; a local minimum can make it < 0
        increase = max(with_q.rss - rss_without - own, 0.0) / self.s ** 2
        d = min(5, 2 * self.sizes[q] - 3)
        if self.sigma is not None:
            return chdtrc(d, increase / self.sigma ** 2), increase / self.sigma ** 2, self.sigma, np.inf
        nu = float(np.sum(2 * self.sizes[rest] - 3) - 7)
        sig2 = rss_without / self.s ** 2 / nu
        return fdtrc(d, nu, increase / sig2 / d), increase / sig2, np.sqrt(sig2), nu

    def outside(self, members, fit: FamilyFit, q):
        """Plane q (not a member) joins the family, refitted from the members' fit."""
        a_q = plane_vector_from_points(fit.H0, fit.e, *self.pairs_n[q])
        with_q = self._refit(list(members) + [q], fit, np.vstack([fit.a, a_q]))
        return self._verdict(q, with_q, len(members), fit.rss, members), with_q

    def member(self, members, fit: FamilyFit, q):
        """Member q leaves the family: the rest refitted from the members' fit and afresh (a
        moved q may have bent that fit into a minimum the rest alone would not choose)."""
        keep = members != q
        rest = members[keep]
        sub = [self.pairs_n[p] for p in rest]
        without = min(self._refit(rest, fit, fit.a[keep]), fit_static_family(sub, *static_family_from_points(sub)),
                      key=lambda f: f.rss if np.isfinite(f.rss) else np.inf)
        return self._verdict(q, fit, int(np.flatnonzero(~keep)[0]), without.rss, rest), without

    def _proxy(self, members, fit: FamilyFit, q):
        """A cheap rank for outside plane q: its Sampson error with the family held and a_q
        linear, as a χ² p-value at the members' σ (optimistic, the family's error ignored)."""
        x1, x2 = self.pairs_n[q]
        H = fit.H0 + np.outer(fit.e, plane_vector_from_points(fit.H0, fit.e, x1, x2))
        r = sampson_residuals(np.broadcast_to(H, (len(x1), 3, 3)), homogeneous(x1), x2)
        nu = np.sum(2 * self.sizes[members] - 3) - 7
        return chdtrc(2 * self.sizes[q] - 3, float(np.sum(r ** 2)) / (fit.rss / nu))

    def forward_search(self, triple, fit: FamilyFit):
        """Grow the consensus from a triple one plane at a time, the family refitted each time
        (the forward search of Atkinson & Riani): outside planes are tried in the order of
        :meth:`_proxy` and the first whose test passes joins; when none passes, members are
        tested leaving, the least consistent failing one is dropped and the search grows again.
        A family fitted on more planes fixes F better, so a moved plane that a small consensus
        would accept is refused by the grown one.

        Returns (consensus (k,) bool, p-value, statistic, σ, σ dof), each (k,): every plane
        judged against the final consensus (joining it, or leaving it)."""
        k = len(self.pairs_n)
        members = np.array(sorted(triple))
        verdicts = np.zeros((k, 4))
        seen = set()
        while members.tobytes() not in seen:
            seen.add(members.tobytes())
            outside = sorted((q for q in range(k) if q not in members), key=lambda q: -self._proxy(members, fit, q))
            joined = None
            for q in outside:
                verdicts[q], with_q = self.outside(members, fit, q)
                if verdicts[q, 0] >= self.level:
                    joined = q
                    break
            if joined is not None:
                order = np.r_[members, joined]  # the order of the refit's planes
                perm = np.argsort(order)
                members, fit = order[perm], FamilyFit(with_q.H0, with_q.e, with_q.a[perm], with_q.rss)
                continue
            if len(members) < 3:  # two planes given as static: neither can be tested without the other
                verdicts[members] = (np.nan, np.nan, np.nan, np.nan)
                break
            judged = [self.member(members, fit, q) for q in members]
            for q, (v, _) in zip(members, judged):
                verdicts[q] = v
            worst = int(np.argmin([v[0] for v, _ in judged]))
            if judged[worst][0][0] >= self.level or len(members) <= 3:
                break
            members, fit = members[members != members[worst]], judged[worst][1]
        consensus = np.zeros(k, bool)
        consensus[members] = True
        return Found(consensus, verdicts[:, 0], verdicts[:, 1], verdicts[:, 2], verdicts[:, 3], fit)

    def key(self, found: "Found", own):
        """The rank of a consensus among others: most planes, then the least squared error of
        the whole scene, the family's on the consensus plus each other plane's under its own
        homography (``own`` (k,)): the likelihood of the split, all splits of one consensus size
        having the same number of parameters. The sum of the members' statistics, a consensus's
        strain, ranks a family bent around a moved plane as often first as last."""
        return int(found.consensus.sum()), -(found.fit.rss + float(np.sum(own[~found.consensus])))

    def exchange(self, found: "Found", own, fixed) -> "Found":
        """The best consensus one swap away (an outside plane in, a member out, except the
        ``fixed`` (k,) bool ones) while a swap lowers the scene's error (:meth:`key`), each grown
        and tested again by :meth:`forward_search`: a forward search that took a moved plane in
        early, while the family was loose, keeps it, and drops a static plane in its place."""
        seen = {found.consensus.tobytes()}
        while True:
            members = np.flatnonzero(found.consensus)
            outside = np.flatnonzero(~found.consensus)
            best = None
            for q in outside:
                a_q = plane_vector_from_points(found.fit.H0, found.fit.e, *self.pairs_n[q])
                for row, m in enumerate(members):
                    if fixed[m]:
                        continue
                    trial = np.r_[members[members != m], q]
                    fit = self._refit(trial, found.fit, np.vstack([np.delete(found.fit.a, row, 0), a_q]))
                    err = fit.rss + float(np.sum(own[outside[outside != q]])) + own[m]
                    if np.isfinite(err) and (best is None or err < best[0]):
                        perm = np.argsort(trial)
                        best = (err, trial[perm], FamilyFit(fit.H0, fit.e, fit.a[perm], fit.rss))
            if best is None or -best[0] <= self.key(found, own)[1]:
                return found
            grown = self.forward_search(best[1], best[2])
            if grown.consensus.tobytes() in seen or self.key(grown, own) <= self.key(found, own):
                return found
            seen.add(grown.consensus.tobytes())
            found = grown


@dataclass(frozen=True)
class Found:
    """A consensus of :meth:`Judge.forward_search` (k,) bool, every plane's p-value, statistic,
    σ and σ dof (k,) against it, and its family."""

    consensus: np.ndarray
    p_value: np.ndarray
    statistic: np.ndarray
    sigma: np.ndarray
    sigma_dof: np.ndarray
    fit: FamilyFit
