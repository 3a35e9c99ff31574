"""Particle filtering over affine warps with batched sampling, the search half of IVT and LSST.

State of one particle, IVT's "geometric" affine parameters (Ross et al. 2008, Sec. 3.3):
``[cx, cy, scale, theta, aspect, skew]``. The warp maps template coordinates ``(u, v)``
(pixels of the ``T x T`` template, centred on 0) to the image:
``[x, y] = [cx, cy] + scale * R(theta) R(-skew) diag(1, aspect) R(skew) [u, v]``,
so the box is ``T * scale`` wide and ``T * scale * aspect`` high.

All particles are sampled at once: one (N, T*T) pair of float32 coordinate maps and one
``cv2.remap`` (bilinear, border replicated) give the (N, T*T) observation matrix.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.vision.base import (
    Box,
    Prior,
    TrackerStateError,
    TrackResult,
    VisionInputError,
    box_from_center,
    check_box,
    foreground_fraction,
    histogram,
    to_gray_float,
)
from edge.vision.subspace import Subspace, sklm_update

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class ParticleParams:
    """Search and model parameters shared by IVT and LSST (one set for every sequence).

    n_particles: particles per frame (IVT's paper used 600; <= 300 keeps 150 updates/s).
    template: side of the square template, px (32 in both papers).
    sigma_xy_px: 1-sigma frame-to-frame translation, px.
    sigma_log_scale, sigma_theta_rad, sigma_log_aspect, sigma_skew_rad: the other affine
    parameters' 1-sigma steps (scale and aspect multiplicative).
    likelihood_sigma: the particle weight is ``exp(-distance / likelihood_sigma)`` with
    distance the residual energy over the template (sum over T*T pixels of intensities in [0, 1]);
    IVT's "condenssig".
    max_basis: eigenvectors kept (16 in IVT). batch_size: samples per subspace update (5).
    forget: forgetting factor f of the incremental PCA (1 = never forget).
    wide_fraction, wide_factor: that share of the particles takes translation steps
    ``wide_factor`` times larger, so a sudden jump (a hand-held camera, a fast hand) is still
    covered while the rest keep the search fine (our addition; IVT uses one Gaussian).
    prior_fraction: share of particles re-centred on a :class:`Prior` when one is given.
    mask_floor: weight factor of a particle whose box has no foreground (1 = ignore the mask).
    confidence_mse: the per-pixel mean squared residual at which confidence is 1/e.
    seed: random seed; ``init`` resets the generator so a run is reproducible.
    """

    n_particles: int = 300
    template: int = 32
    sigma_xy_px: float = 4.0
    sigma_log_scale: float = 0.01
    sigma_theta_rad: float = 0.0
    sigma_log_aspect: float = 0.002
    sigma_skew_rad: float = 0.0
    likelihood_sigma: float = 0.25
    max_basis: int = 16
    batch_size: int = 5
    forget: float = 0.99
    wide_fraction: float = 0.0
    wide_factor: float = 4.0
    prior_fraction: float = 0.5
    mask_floor: float = 0.2
    confidence_mse: float = 0.01
    seed: int = 0

    def __post_init__(self) -> None:
        checks = {
            "n_particles": self.n_particles >= 1,
            "template": 4 <= self.template <= 128,
            "likelihood_sigma": self.likelihood_sigma > 0,
            "max_basis": self.max_basis >= 1,
            "batch_size": self.batch_size >= 1,
            "forget": 0 < self.forget <= 1,
            "prior_fraction": 0 <= self.prior_fraction <= 1,
            "wide_fraction": 0 <= self.wide_fraction <= 1,
            "wide_factor": self.wide_factor >= 1,
            "mask_floor": 0 < self.mask_floor <= 1,
            "confidence_mse": self.confidence_mse > 0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise VisionInputError(f"bad tracker parameter(s): {', '.join(bad)} in {self}")

    @property
    def sigmas(self) -> F64:
        return np.array([self.sigma_xy_px, self.sigma_xy_px, self.sigma_log_scale,
                         self.sigma_theta_rad, self.sigma_log_aspect, self.sigma_skew_rad])


def template_grid(t: int) -> F32:
    """(3, t*t) float32 rows ``[1, u, v]``: template coordinates, row-major, centred on 0."""
    c = np.arange(t, dtype=np.float32) - np.float32((t - 1) / 2.0)
    v, u = np.meshgrid(c, c, indexing="ij")
    return np.vstack([np.ones(t * t, np.float32), u.ravel(), v.ravel()])


def affine_matrices(states: F64) -> F64:
    """(N, 6) geometric parameters -> (N, 2, 2) linear parts of the warps."""
    s, th, a, ph = states[:, 2], states[:, 3], states[:, 4], states[:, 5]
    cth, sth, cph, sph = np.cos(th), np.sin(th), np.cos(ph), np.sin(ph)
    # R(th) R(-ph) diag(1, a) R(ph), expanded.
    m = np.empty((states.shape[0], 2, 2))
    cp = cth * cph + sth * sph  # cos(th - ph)
    sp = sth * cph - cth * sph  # sin(th - ph)
    m[:, 0, 0] = cp * cph - a * sp * sph
    m[:, 0, 1] = -cp * sph - a * sp * cph
    m[:, 1, 0] = sp * cph + a * cp * sph
    m[:, 1, 1] = -sp * sph + a * cp * cph
    return m * s[:, None, None]


def warp_batch(gray: F32, states: F64, t: int, grid: F32 | None = None) -> F32:
    """Sample every particle's t x t patch: (N, t*t) float32, bilinear, border replicated.

    ``grid`` is :func:`template_grid`'s (3, t*t) ``[1; u; v]`` (built when not given); both
    coordinate maps come from one matrix product ``[cx, a00, a01; cy, a10, a11] @ grid``.
    """
    g = grid if grid is not None else template_grid(t)
    n = states.shape[0]
    m = affine_matrices(states)
    coef = np.empty((2 * n, 3), np.float32)
    coef[:n, 0], coef[:n, 1], coef[:n, 2] = states[:, 0], m[:, 0, 0], m[:, 0, 1]
    coef[n:, 0], coef[n:, 1], coef[n:, 2] = states[:, 1], m[:, 1, 0], m[:, 1, 1]
    maps = coef @ g
    out = cv2.remap(gray, maps[:n], maps[n:], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, np.float32)


def state_from_box(box: Box, t: int) -> F64:
    x, y, w, h = check_box(box)
    return np.array([x + w / 2.0, y + h / 2.0, w / t, 0.0, h / w, 0.0])


def box_from_state(state: F64, t: int) -> Box:
    w = float(state[2]) * t
    h = w * float(state[4])
    return box_from_center(float(state[0]), float(state[1]), w, h)


class AffineParticleTracker(ABC):
    """Condensation over affine warps with a PCA subspace appearance model (IVT, LSST).

    Subclasses give the observation distance of each particle (:meth:`_distance`) and what to
    learn from the chosen one (:meth:`_finish`).
    """

    name = "particle"

    def __init__(self, params: ParticleParams | None = None) -> None:
        self.params = params if params is not None else ParticleParams()
        self._grid = template_grid(self.params.template)
        self._rng = np.random.default_rng(self.params.seed)
        self._states: F64 | None = None
        self._weights: F64 | None = None
        self._model: Subspace | None = None
        self._batch: list[F32] = []
        self._frame_shape: tuple[int, ...] = ()

    # --- the public interface -----------------------------------------------------------------
    def init(self, frame: NDArray[np.uint8], box: Box) -> None:
        gray = to_gray_float(frame)
        self._frame_shape = gray.shape
        t = self.params.template
        self._rng = np.random.default_rng(self.params.seed)
        state = state_from_box(box, t)
        self._set_states(state)
        patch = warp_batch(gray, state[None, :], t, self._grid)[0]
        self._model = Subspace.start(patch)
        self._batch = []

    def relocate(self, box: Box) -> None:
        self._require()
        assert self._states is not None and self._weights is not None
        old = self._states[int(np.argmax(self._weights))].copy()
        new = state_from_box(box, self.params.template)
        new[3], new[5] = old[3], old[5]
        self._set_states(new)

    def track(self, frame: NDArray[np.uint8], prior: Prior | None = None,
              mask: NDArray[np.uint8] | None = None) -> TrackResult:
        self._require()
        assert self._states is not None and self._weights is not None and self._model is not None
        p = self.params
        gray = to_gray_float(frame)
        if gray.shape != self._frame_shape:
            raise VisionInputError(f"frame is {gray.shape}, the tracker was started on "
                                   f"{self._frame_shape}")
        if mask is not None and mask.shape != gray.shape:
            raise VisionInputError(f"mask is {mask.shape}, the frame is {gray.shape}")
        states = self._propagate(prior)
        obs = warp_batch(gray, states, p.template, self._grid)
        dist, aux = self._distance(obs, self._model)
        logw = -dist / p.likelihood_sigma
        if mask is not None:
            t = p.template
            boxes = np.column_stack([states[:, 0] - states[:, 2] * t / 2,
                                     states[:, 1] - states[:, 2] * states[:, 4] * t / 2,
                                     states[:, 2] * t, states[:, 2] * states[:, 4] * t])
            fg = foreground_fraction(mask, boxes)
            logw = logw + np.log(p.mask_floor + (1.0 - p.mask_floor) * fg)
        best = int(np.argmax(logw))
        w = np.exp(logw - logw[best])
        self._states, self._weights = states, w / w.sum()
        state = states[best]
        template = obs[best].reshape(p.template, p.template)
        mse_equiv, occlusion, sample = self._finish(best, obs, aux, self._model)
        conf = float(np.exp(-mse_equiv / p.confidence_mse))
        box = box_from_state(state, p.template)
        return TrackResult(
            box=box, center=(float(state[0]), float(state[1])), confidence=conf,
            template=template, histogram=histogram(template), occlusion=occlusion,
            state=tuple(float(v) for v in state), sample=sample, tracker=self.name)

    def shift_to(self, frame: NDArray[np.uint8], result: TrackResult,
                 center: tuple[float, float]) -> TrackResult:
        """Move the last ``track``'s answer to ``center`` (image px; a drift correction,
        :mod:`edge.vision.drift`): the whole particle set is translated by the same shift, and
        the result is re-made at the moved state (template, histogram, confidence and the
        sample ``learn`` would add, with the current appearance model). The appearance is
        untouched.

        Raises:
            TrackerStateError: before ``init`` or with another tracker's result.
            VisionInputError: a non-finite centre.
        """
        self._require()
        assert self._states is not None and self._model is not None
        if result.tracker != self.name or len(result.state) != 6:
            raise TrackerStateError(f"{self.name}.shift_to() needs a result of its own track()")
        if not (np.isfinite(center[0]) and np.isfinite(center[1])):
            raise VisionInputError(f"shift_to centre must be finite, got {center}")
        p = self.params
        state = np.asarray(result.state, dtype=np.float64).copy()
        d = np.array([float(center[0]) - state[0], float(center[1]) - state[1]])
        self._states = self._states.copy()
        self._states[:, 0:2] += d
        state[0:2] += d
        gray = to_gray_float(frame)
        obs = warp_batch(gray, state[None, :], p.template, self._grid)
        _, aux = self._distance(obs, self._model)
        mse_equiv, occlusion, sample = self._finish(0, obs, aux, self._model)
        template = obs[0].reshape(p.template, p.template)
        return TrackResult(
            box=box_from_state(state, p.template), center=(float(state[0]), float(state[1])),
            confidence=float(np.exp(-mse_equiv / p.confidence_mse)), template=template,
            histogram=histogram(template), occlusion=occlusion,
            state=tuple(float(v) for v in state), sample=sample, tracker=self.name)

    def learn(self, frame: NDArray[np.uint8], result: TrackResult) -> None:
        """Queue the result's sample; every ``batch_size`` samples update the subspace."""
        self._require()
        assert self._model is not None
        if result.tracker != self.name or result.sample is None:
            raise TrackerStateError(f"{self.name}.learn() needs a result of its own track()")
        if not self._accept(result):
            return
        self._batch.append(result.sample)
        if len(self._batch) >= self.params.batch_size:
            self._model = sklm_update(self._model, np.stack(self._batch), self.params.forget,
                                      self.params.max_basis)
            self._batch = []

    def appearance_snapshot(self) -> tuple[Subspace, list[F32]]:
        """The appearance model as it is now (for :meth:`restore_appearance`)."""
        import copy

        self._require()
        assert self._model is not None
        return copy.deepcopy(self._model), [b.copy() for b in self._batch]

    def restore_appearance(self, snapshot: tuple[Subspace, list[F32]]) -> None:
        """Put back an appearance model taken by :meth:`appearance_snapshot` (the search's
        particles are left where they are)."""
        import copy

        self._require()
        model, batch = snapshot
        self._model = copy.deepcopy(model)
        self._batch = [b.copy() for b in batch]

    def update(self, frame: NDArray[np.uint8], prior: Prior | None = None,
               mask: NDArray[np.uint8] | None = None) -> TrackResult:
        result = self.track(frame, prior, mask)
        self.learn(frame, result)
        return result

    @property
    def appearance(self) -> F32:
        self._require()
        assert self._model is not None
        t = self.params.template
        return self._model.mean.reshape(t, t).astype(np.float32)

    @property
    def model(self) -> Subspace:
        """The current PCA appearance model (read only)."""
        self._require()
        assert self._model is not None
        return self._model

    # --- internals ----------------------------------------------------------------------------
    def _require(self) -> None:
        if self._states is None:
            raise TrackerStateError(f"{self.name}: call init(frame, box) first")

    def _set_states(self, state: F64) -> None:
        n = self.params.n_particles
        self._states = np.repeat(state[None, :], n, axis=0)
        self._weights = np.full(n, 1.0 / n)

    def _propagate(self, prior: Prior | None) -> F64:
        """Resample by weight, then diffuse (Ross et al. Sec. 3.3: Gaussian dynamics)."""
        assert self._states is not None and self._weights is not None
        p = self.params
        n = p.n_particles
        idx = self._rng.choice(n, size=n, p=self._weights)
        states = self._states[idx].copy()
        noise = self._rng.standard_normal((n, 6)) * p.sigmas
        kw = int(round(n * p.wide_fraction))
        if kw:
            noise[n - kw:, 0:2] *= p.wide_factor
        states[:, 0:2] += noise[:, 0:2]
        states[:, 2] *= np.exp(noise[:, 2])
        states[:, 3] += noise[:, 3]
        states[:, 4] *= np.exp(noise[:, 4])
        states[:, 5] += noise[:, 5]
        # Keep the window sane: at least 4 px wide, at most the frame's larger side, aspect
        # within 1:10 (a collapsed window would match any flat patch).
        t = p.template
        states[:, 2] = np.clip(states[:, 2], 4.0 / t, max(self._frame_shape) / t)
        states[:, 4] = np.clip(states[:, 4], 0.1, 10.0)
        # and its centre on the frame (outside it the patch is replicated border only).
        states[:, 0] = np.clip(states[:, 0], 0.0, self._frame_shape[1] - 1.0)
        states[:, 1] = np.clip(states[:, 1], 0.0, self._frame_shape[0] - 1.0)
        if prior is not None and p.prior_fraction > 0:
            k = int(round(n * p.prior_fraction))
            states[:k, 0:2] = np.asarray(prior.center_xy) + \
                self._rng.standard_normal((k, 2)) * prior.sigma_px
        return states

    def _accept(self, result: TrackResult) -> bool:
        return True

    @abstractmethod
    def _distance(self, obs: F32, model: Subspace) -> tuple[F64, object]:
        """(N,) residual distances of the observations (N, d) to the model, plus scratch."""

    @abstractmethod
    def _finish(self, best: int, obs: F32, aux: object,
                model: Subspace) -> tuple[float, float, F32]:
        """For the chosen particle: (per-pixel mse-equivalent, occlusion share, sample)."""
