"""Nonlinear input estimator: the servo command that makes the model's input map realise a desired rate.

Continuous law (paper Section III-C)::

    u_dot = Gamma M(x, u) (v - h(x, u)),       J = dh/du (n_x, n_u),  Gamma = diag(gamma) > 0

with ``M`` one of

- ``"dls"`` (default): damped least squares M = J^T (J J^T + mu^2 I)^-1. Near a singular J (a servo
  direction that barely moves the tip) it stays bounded, |M| <= 1 / (2 mu), instead of blowing up
  like the pseudo-inverse; for mu -> 0 and full-rank J it is the right pseudo-inverse, so the error
  v - h decays at rate Gamma in every direction J can reach.
- ``"transpose"``: gradient flow M = J^T on |v - h|^2 / 2; simplest, slower where J is small.

``residual_weights`` W (one per state component, default all 1) weight the rate error before either
form: J <- W J, (v - h) <- W (v - h). A zero weight leaves that component to itself - used for the tip
height and the twist of the simulated PCC arm, which its six cables can barely (z) or not at all (the
PCC model has no torsion) move: with W = 1 there, a 0.01-sized singular value of J would be inverted
into large servo motions chasing an error that cannot be removed.

Null-space centring (``centring_gain_per_s`` c > 0): u_dot += -c (I - M J)(u - u_c), which pulls the
command towards the centre u_c (the start command) only along the directions that change no weighted
rate. Six servos for the four weighted components of the simulated arm (x, y and the two tilts) leave
a two-dimensional null space - the common-mode tension of each module - in which the command would
otherwise drift (slackening a module's cables until it loses authority).

``jacobian`` says where J in M is evaluated:

- ``"state"``: J = dh/du at (x, u_k) every step (the paper's law).
- ``"centre"`` (the chord or frozen-Jacobian variant): J0 = dh/du at the centre (x_ref, u_c) - the model's
  operating point and the start command the controller sets with :meth:`InputEstimator.set_centre` - for M
  and the centring projector; h(x, u_k) in the residual stays the full model. Why: the simulated arm's static input
  gain d(xy)/du is nearly constant over the workspace (within a few % over the 5 cm circle), but the
  identified first-order model's dh/du is not - its x-u and u-u terms absorb the inertia the model lacks,
  and on the circle the y-row entries of module 2's servos change sign. Inverting that J turned the
  descent direction round: the estimator drove servos 4/5 the wrong way until they ran into the command
  range and the arm snapped 60-80 mm off the circle once per revolution. With J0 the direction keeps the
  arm's sign; the rate error still decays while J(x, u) M(J0) has its eigenvalues in the right half
  plane (the step: dt max|eig(Gamma J M)| < 2, as below).

``backtracking_steps`` n > 0: after the projection, the step u_{k+1} - u_k is halved (up to n times, then
no step at all) until the weighted model residual |W (v - h(x, u_{k+1}))| is no larger than
|W (v - h(x, u_k))|. Where the model's own h slopes against the J0 direction (the same fit artefact, seen
at high gain on the simulated arm) the plain step runs the command into the limits; with backtracking it
holds instead. 3 by default (docs/calibration.md, "The snapping at the range limits").

Per step (reads x, u_k and v of this tick, produces u_{k+1}): forward Euler then projection onto the
servo limits::

    u_{k+1} = clip(u_k + dt Gamma M(x, u_k) (v - h(x, u_k)), lower, upper)

Linearising h around u_k, the rate error evolves as (v - h)_{k+1} = (I - dt J Gamma M)(v - h)_k, so the
step is stable when every eigenvalue of dt J Gamma M lies in (0, 2): dt lambda_max(Gamma J M) < 2
(for "dls" with a scalar gamma the eigenvalues of J M are s^2 / (s^2 + mu^2) <= 1 over the singular
values s of J, so dt gamma < 2 suffices; for "transpose" it is dt gamma s_max^2 < 2).
:meth:`InputEstimator.stability_number` returns dt max|eig(J Gamma M)| for a given point.

The estimator holds no state: the caller owns u (the previous command).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from common.errors import ConfigError, InputError, NumericalError
from core.linalg import checked_vector

METHODS = ("dls", "transpose")
JACOBIAN_POINTS = ("state", "centre")


class InputMap(Protocol):
    """What the estimator needs from a model (SindyModel provides it)."""

    n_x: int
    n_u: int

    def h_and_jacobian_u(self, x: ArrayLike, u: ArrayLike) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class EstimatorParams:
    """``gamma`` (1/s): one value for all inputs or one per input (a bare number is taken as one value);
    ``method`` "dls" or "transpose"; ``damping_mu`` the DLS damping in units of J ((m/s)/rad);
    ``jacobian`` "state" (J at (x, u_k)) or "centre" (J at the centre set by ``set_centre``);
    ``backtracking_steps`` step halvings before a step that increases the model residual is dropped (0 = off)."""

    gamma: tuple[float, ...] = (1.96432,)  # calibrated (softsmith calibrate)
    method: str = "dls"
    damping_mu: float = 0.02438  # calibrated
    # track x and y; leave z (cables shorten a module only by axial strain), the tilts and the twist (no torsion
    # in a PCC arm) to the null space, centred on the start command
    residual_weights: tuple[float, ...] = (1.0, 1.0, 0.0, 0.0, 0.0, 0.0)
    centring_gain_per_s: float = 0.56284  # calibrated
    # dh/du at the workspace centre: the identified model's dh/du changes sign on module 2's servos away from it
    # and drove the arm off the circle (docs/calibration.md, "The snapping at the range limits")
    jacobian: str = "centre"
    # a step that raises the model residual halved up to 3 times: without it the estimator runs the commands into
    # their limits at medium and high gain on some seeds ("snapping", 20-55 mm off the circle; docs/calibration.md)
    backtracking_steps: int = 3

    def __post_init__(self) -> None:
        gamma = self.gamma
        if isinstance(gamma, int | float) and not isinstance(gamma, bool):
            gamma = (float(gamma),)
            object.__setattr__(self, "gamma", gamma)
        if not isinstance(gamma, tuple) or len(gamma) < 1:
            raise ConfigError(f"estimator.gamma must be a number or a tuple of numbers, got {gamma!r}")
        for g in gamma:
            if not (isinstance(g, int | float) and g > 0 and math.isfinite(g)):
                raise ConfigError(f"estimator.gamma entries must be positive and finite, got {gamma!r}")
        if self.method not in METHODS:
            raise ConfigError(f"estimator.method {self.method!r} unknown; valid: {', '.join(METHODS)}")
        if isinstance(self.backtracking_steps, bool) or not (
                isinstance(self.backtracking_steps, int) and self.backtracking_steps >= 0):
            raise ConfigError(f"estimator.backtracking_steps must be an integer >= 0, got {self.backtracking_steps!r}")
        if self.jacobian not in JACOBIAN_POINTS:
            raise ConfigError(f"estimator.jacobian {self.jacobian!r} unknown; valid: {', '.join(JACOBIAN_POINTS)}")
        if not (self.damping_mu >= 0 and math.isfinite(self.damping_mu)):
            raise ConfigError(f"estimator.damping_mu must be >= 0 and finite, got {self.damping_mu!r}")
        if not (self.centring_gain_per_s >= 0 and math.isfinite(self.centring_gain_per_s)):
            raise ConfigError(f"estimator.centring_gain_per_s must be >= 0, got {self.centring_gain_per_s!r}")
        w = self.residual_weights
        if not w or not all(isinstance(v, int | float) and v >= 0 and math.isfinite(v) for v in w):
            raise ConfigError(f"estimator.residual_weights must be >= 0 and finite, got {w!r}")
        if self.method == "dls" and self.damping_mu == 0 and min(w) == 0:
            raise ConfigError("estimator.residual_weights with a zero need damping_mu > 0 (the DLS system is singular)")


class InputEstimator:
    """u_{k+1} = clip(u_k + dt Gamma M (v - h(x, u_k)), lower, upper); see the module doc."""

    def __init__(self, params: EstimatorParams, model: InputMap, lower_rad: ArrayLike, upper_rad: ArrayLike):
        self.params = params
        self.model = model
        n_u = int(model.n_u)
        lower = np.asarray(lower_rad, dtype=float).copy()
        upper = np.asarray(upper_rad, dtype=float).copy()
        if lower.shape != (n_u,) or upper.shape != (n_u,):
            raise ConfigError(f"limits must have shape ({n_u},), got {lower.shape} and {upper.shape}")
        if not (np.isfinite(lower).all() and np.isfinite(upper).all() and (upper > lower).all()):
            raise ConfigError(f"limits must be finite with upper > lower, got {lower}, {upper}")
        if len(params.gamma) == 1:
            gamma = np.full(n_u, params.gamma[0])
        elif len(params.gamma) == n_u:
            gamma = np.asarray(params.gamma, dtype=float)
        else:
            raise ConfigError(f"estimator.gamma has {len(params.gamma)} entries, need 1 or {n_u}")
        self.lower_rad = lower
        self.upper_rad = upper
        self.gamma = gamma
        self._mu2_eye = params.damping_mu**2 * np.eye(int(model.n_x))
        n_x = int(model.n_x)
        if len(params.residual_weights) not in (1, n_x):
            raise ConfigError(f"estimator.residual_weights has {len(params.residual_weights)} entries, need 1 or {n_x}")
        self.weights = np.broadcast_to(np.asarray(params.residual_weights, dtype=float), (n_x,)).copy()
        self._eye_u = np.eye(n_u)
        self._dls = params.method == "dls"
        self._frozen = params.jacobian == "centre"
        self.set_centre((lower + upper) / 2.0)

    def set_centre(self, centre_rad: ArrayLike) -> None:
        """The command u_c the null-space centring pulls towards (the controller sets the start command);
        with ``jacobian = "centre"`` also J0 = dh/du at (x_ref, u_c). x_ref is the model's operating point
        (the mean pose of its identification data, which starts from the same mid-range command), not a
        run's measured start pose: the tracker noise on z and the twist is about one x_scale of the model
        there and would move J0 from run to run."""
        self.centre_rad = np.clip(self._check(centre_rad, self.model.n_u, "centre_rad"), self.lower_rad, self.upper_rad)
        if self._frozen:
            x_ref = np.asarray(getattr(self.model, "x_ref", np.zeros(self.model.n_x)), dtype=float)
            self.jacobian_centre = self.model.h_and_jacobian_u(x_ref, self.centre_rad)[1]
        else:
            self.jacobian_centre = None

    _check = staticmethod(checked_vector)

    def _direction(self, jac: np.ndarray, residual: np.ndarray) -> np.ndarray:
        """M (v - h): J^T (J J^T + mu^2 I)^-1 r via one solve, or J^T r (J, r row-weighted by W)."""
        jac = self.weights[:, None] * jac
        residual = self.weights * residual
        if not self._dls:
            return jac.T @ residual
        try:
            return jac.T @ np.linalg.solve(jac @ jac.T + self._mu2_eye, residual)
        except np.linalg.LinAlgError as exc:
            raise NumericalError(f"J J^T + mu^2 I is singular (damping_mu={self.params.damping_mu}): {exc}") from exc

    def _null_component(self, jac: np.ndarray, w: np.ndarray) -> np.ndarray:
        """(I - M J) w with the weighted J: the part of w along the servo directions that change no weighted
        rate (to first order); one solve with a vector, not the projector matrix."""
        wj = self.weights[:, None] * jac
        mu2 = max(self.params.damping_mu, 1e-6) ** 2
        return w - wj.T @ np.linalg.solve(wj @ wj.T + mu2 * np.eye(wj.shape[0]), wj @ w)

    def _null_projector(self, jac: np.ndarray) -> np.ndarray:
        """I - M J (for analysis and tests; ``step`` uses :meth:`_null_component`)."""
        return np.column_stack([self._null_component(jac, e) for e in self._eye_u])

    def step(self, x: ArrayLike, u: ArrayLike, v: ArrayLike, dt_s: float) -> np.ndarray:
        """Read (x, u_k, v), return u_{k+1} = clip(u_k + dt Gamma M (v - h(x, u_k)), lower, upper).

        Bad input (shape, NaN/Inf, dt_s <= 0) raises InputError; a singular DLS system or a non-finite
        update raises NumericalError.
        """
        x = self._check(x, self.model.n_x, "x")
        u = self._check(u, self.model.n_u, "u")
        v = self._check(v, self.model.n_x, "v")
        if not (isinstance(dt_s, int | float) and dt_s > 0 and math.isfinite(dt_s)):
            raise InputError(f"dt_s must be positive and finite, got {dt_s!r}")
        h, jac = self.model.h_and_jacobian_u(x, u)
        if self._frozen:
            jac = self.jacobian_centre
        u_dot = self.gamma * self._direction(jac, v - h)
        if self.params.centring_gain_per_s > 0:
            u_dot = u_dot - self.params.centring_gain_per_s * self._null_component(jac, u - self.centre_rad)
        u_next = u + dt_s * u_dot
        if not np.isfinite(u_next).all():
            raise NumericalError(f"input estimator produced a non-finite command from x={x}, u={u}, v={v}")
        u_next = np.clip(u_next, self.lower_rad, self.upper_rad)
        if self.params.backtracking_steps:
            u_next = self._backtrack(x, u, v, h, u_next)
        return u_next

    def _backtrack(self, x: np.ndarray, u: np.ndarray, v: np.ndarray, h: np.ndarray, u_next: np.ndarray) -> np.ndarray:
        """Halve the step u_next - u (at most ``backtracking_steps`` times, else no step) until the weighted
        model residual |W (v - h(x, u_next))| is no larger than at u: the step never moves the command where
        the model itself says the rate error grows (where J(x, u) M has turned round)."""
        r0 = float(np.sum((self.weights * (v - h)) ** 2))
        step = u_next - u
        for _ in range(self.params.backtracking_steps + 1):
            h_new, _ = self.model.h_and_jacobian_u(x, u + step)
            if float(np.sum((self.weights * (v - h_new)) ** 2)) <= r0:
                return u + step
            step = 0.5 * step
        return u.copy()

    def stability_number(self, x: ArrayLike, u: ArrayLike, dt_s: float) -> float:
        """dt max|eig(J Gamma M)| at (x, u) (M from J0 with ``jacobian = "centre"``): the Euler step is
        stable (locally) when this is < 2."""
        x = self._check(x, self.model.n_x, "x")
        u = self._check(u, self.model.n_u, "u")
        _, jac = self.model.h_and_jacobian_u(x, u)
        jac = self.weights[:, None] * jac
        jm = self.weights[:, None] * self.jacobian_centre if self._frozen else jac
        if self._dls:
            m = jm.T @ np.linalg.inv(jm @ jm.T + self._mu2_eye)
        else:
            m = jm.T
        return float(dt_s * np.abs(np.linalg.eigvals(jac @ (self.gamma[:, None] * m))).max())
