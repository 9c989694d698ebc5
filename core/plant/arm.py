"""The simulated two-module cable-driven soft arm (the plant), a pure object.

Model (docs/method.md, "The simulated arm"): lumped PCC dynamics in q in R^6
(``(dx, dy, dL)`` per module, see :mod:`core.plant.kinematics`)

    M(q) q_ddot + C(q, q_dot) q_dot + D q_dot + K q + G(q) = -A^T T

- three point masses: module 1 at its arc midpoint, module 2 at its arc midpoint, the sensor at the
  tip; ``M = sum_j m_j J_j^T J_j + m_floor I`` (J_j the Jacobian of mass point j), and the matching
  Coriolis/centrifugal term ``C q_dot = sum_j m_j J_j^T (d2 p_j / dt2 at q_ddot = 0)`` so the model is
  the exact Lagrangian of the lumped masses (energy is conserved without damping);
- ``K = blkdiag(k_b, k_b, k_a)`` per module, ``k_b = k_theta / d^2``;
- ``G = -sum_j m_j J_j^T g``;
- cable paths ``path = path0 + A q`` (block lower-triangular A: module-2 cables run through module 1),
  unilateral tensions ``T_i = max(0, k_c s_i + c_c s_dot_i)`` while the stretch
  ``s_i = path_i - free_i > 0``, else 0, with ``free_i = l_i0 - r_p u_i`` (servo angle u_i winds the
  cable); ``l_i0`` is chosen so that the rest state at u = 0 carries exactly the pretension;
- ``D = M0 Phi diag(2 zeta omega) Phi^T M0``: modal damping, the matrix form of ``2 zeta sqrt(K M)``
  on the linearisation at rest (Phi the M0-normalised modes, omega their frequencies).

Integration (``integrator``, ``substeps`` steps of h = dt / substeps per tick; equations in
``_advance_tick``): each substep advances the servos and the drive (``_actuators``: first-order position lag,
exact over h, then the rate and position limits, then the backlash; before them the servo's velocity profile
when it is on), then the mechanics:

- ``"semi_implicit_euler"`` (the ``ArmParams`` default, 20 substeps = 1 kHz): ``q_dot += h q_ddot(q, q_dot)``,
  then ``q += h q_dot``; first order (undamped energy error ~5 % of the oscillation energy over 2 s at
  1 kHz, far below what zeta = 0.1 removes); explicit, so h must resolve the 104 Hz axial mode.
- ``"newmark"`` (the shipped config, 4 substeps = 5 ms): the trapezoidal rule, one Newton step per
  substep with the tangent of the elastic and cable forces; second order and stable at any h for the stiff
  forces, so 4 substeps replace 20 and the 60 s trajectory is nearer the converged one (0.07 mm against
  Euler-20's 0.3 mm; ``tests/core/test_arm_integrators.py``).

The servo is the Dynamixel's own position loop (a lag and a speed limit, ``ArmParams``), optionally behind its
velocity profile; the play between horn and cable is a dead zone or Dahl friction hysteresis (``drive_play``),
all in ``_actuators``. Where a further mechanism goes (tension-dependent sheath friction, slack): its state gets
rows in the packed state (``S_*``, set in ``Arm.reset``); the drive's in ``_actuators``, a cable law in
``_cable_tension``, whose tangent k_t, c_t the Newmark step uses. Both are called once per substep by either
integrator. The kernels read their parameters from packed arrays by the named indices ``SC_*``, ``V6_*``,
``V3_*``.

Timing (tick k is t_k = k dt): ``step(u_k)`` is called at tick k with the command computed from x_k.
``applied_rad`` = u_k clipped to the servo limits; it enters a FIFO and is the servo *target* during
[t_{k+D-1}, t_{k+D}) (D = ``transport_delay_ticks``); ``step`` integrates [t_k, t_{k+1}) and returns the pose
measured at t_{k+1-L} (L = ``tracker_latency_ticks``). So a command change at tick k first changes the returned
pose of tick k + D + L (the chain's dead time, ``ArmParams.dead_time_ticks``), never earlier; after it, the
servo's position loop (``servo_tau_s``, the profile) and the arm's mechanics shape the response.

Randomness (parameter jitter at ``reset``, servo noise, tracker noise and drift) comes from one
``numpy.random.Generator`` seeded by ``seed``; ``reset()`` re-creates it, so every reset replays the
same run.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numba import njit

from common.errors import ConfigError, InputError, NumericalError
from core.linalg import all_finite, cholesky_solve
from core.plant import kinematics as kin

#: the integrators of ``ArmParams.integrator`` (their equations: ``_advance_tick``)
INTEGRATORS = ("semi_implicit_euler", "newmark")
_EULER, _NEWMARK = range(2)
#: the laws of the play between servo horn and cable (``ArmParams.drive_play``; equations: ``_actuators``)
DRIVE_PLAYS = ("dead_zone", "dahl")
_DEAD_ZONE, _DAHL = range(2)

# ----------------------------------------------------------------------------------------------
# Parameters


#: the fields ``ArmParams.lag_cut`` sets: the chain's dead time cut to one tick, the servo loop as it is
LAG_CUT = {"transport_delay_ticks": 1, "tracker_latency_ticks": 0}


@dataclass(frozen=True)
class ArmParams:
    """Physical and simulation parameters of the arm.

    Defaults are the design values (docs/method.md, "The simulated arm") except two calibrated ones:
    ``cable_stiffness_n_per_m`` 2000 (design ~5000) and ``bending_stiffness_nm_per_rad`` 0.6 (design ~1).
    Taut pretensioned cables add k_c d^2 to the bending stiffness, so with 5000 N/m the first bending mode is 3.8 Hz,
    outside the 1.5-3 Hz the design asks for; 2000 / 0.6 give 2.65 Hz at rest (2.3 Hz at large,
    partly slack, amplitudes) and let the tip hold its rest orientation on a 5 cm circle at mid height
    with every cable taut. The servo range, the start command, the play and the damping are the shipped,
    calibrated arm's (``softsmith calibrate``, docs/calibration.md).
    """

    # geometry (per module; both modules identical)
    length0_m: float = 0.20
    cable_radius_m: float = 0.02
    sensor_offset_m: float = 0.01
    # lumped masses: module 1 and 2 at their arc midpoints, sensor at the tip
    module1_mass_kg: float = 0.35
    module2_mass_kg: float = 0.25
    sensor_mass_kg: float = 0.01
    inertia_floor_kg: float = 1e-3  # small constant added to M(q) (rotary inertia not modelled)
    # elasticity and damping
    bending_stiffness_nm_per_rad: float = 0.6  # k_theta; k_b = k_theta / d^2 (calibrated, see notes)
    axial_stiffness_n_per_m: float = 5000.0
    damping_ratio: float = 0.24709  # calibrated (softsmith calibrate; plausible 0.05-0.3, docs/calibration.md)
    cable_stiffness_n_per_m: float = 2000.0  # cable + sheath + pulley compliance (calibrated)
    cable_damping_ns_per_m: float = 0.0
    pretension_n: float = 2.0
    pulley_radius_m: float = 0.010
    gravity_m_per_s2: float = 9.81
    # mount: base frame in the world; rotation pi about x hangs the arm along -z
    mount_position_m: tuple[float, ...] = (0.0, 0.0, 0.0)
    mount_rotvec_rad: tuple[float, ...] = (math.pi, 0.0, 0.0)
    # servos (same limits for all six). The lag and the rate limit are the Dynamixel's own position loop (X
    # series, ROBOTIS e-manual): PWM = KPP e with KPP = P gain / 128 and e in pulses (4096 a turn), the motor's
    # speed ~ PWM / 885 of its no-load speed (XM430-W350: 46 rpm = 4.8 rad/s at 12 V). So du/dt = e / tau with
    # tau = 885 / (KPP * 4096 / (2 pi) * 4.8 rad/s) = 36.2 s / (P gain): 45 ms at the default P gain 800, saturating
    # at 4.8 rad/s once e > rate * tau (the PWM limit) - a lag and a speed limit. Calibrated: 0.571 s is a compliant
    # loop, P gain ~63 (a soft arm near people); the controller's model was identified at a stiff one (30 ms)
    servo_tau_s: float = 0.57127
    servo_rate_rad_per_s: float = 4.8
    # the safe command range around the start command (the circle needs ~2.2-3.6 rad), inside one horn turn
    servo_lower_rad: float = 1.6
    servo_upper_rad: float = 4.7
    servo_noise_rad: float = 0.001  # Gaussian, redrawn each tick, on the winding angle (encoder/deadband)
    # total play between servo horn and cable (sheath friction, slack; 0 = an ideal drive), and its law:
    # "dead_zone" (the cable waits until the horn has crossed the play) or "dahl" (friction hysteresis: the lost
    # motion builds up smoothly and saturates at half the play; see _actuators)
    backlash_rad: float = 0.05921  # calibrated (softsmith calibrate; at most 0.1 rad, docs/calibration.md)
    drive_play: str = "dead_zone"
    # where a run starts: every servo at this angle, the arm at the static equilibrium it gives; mid range (pi)
    # is the centre of the workspace (mid height on the axis)
    initial_command_rad: float = math.pi
    # the Dynamixel's velocity profile (Profile Velocity(112), Profile Acceleration(108); 0 = infinite, as on the
    # servo): the goal is approached along a trapezoidal velocity trajectory that starts from the profile's present
    # velocity ("velocity override", ROBOTIS e-manual) and the position loop follows that trajectory. Off on the
    # shipped arm (docs/calibration.md, "Mechanisms looked at")
    servo_profile_velocity_rad_per_s: float = 0.0
    servo_profile_acceleration_rad_per_s2: float = 0.0
    # the lag chain's dead times (docs/calibration.md, "The arm's lag chain"): a command computed at tick k reaches the
    # servos' targets transport_delay_ticks later (sensing, communication and the servo bus: the paper's 0.14 s), and
    # the pose a tick reports was measured tracker_latency_ticks earlier (the tracker's measurement cycle and filter)
    transport_delay_ticks: int = 7
    tracker_latency_ticks: int = 5  # calibrated: 0.1 s (an EM tracker's filter lag, docs/calibration.md)
    dt_s: float = 0.02
    # integration: INTEGRATORS, ``substeps`` steps per tick (see _advance_tick). Newmark (implicit in the stiff
    # elastic and cable forces) at 4 substeps: a quarter of the work of Euler at 20 and closer to the converged
    # trajectory (tests/core/test_arm_integrators.py)
    integrator: str = "newmark"
    substeps: int = 4
    # tracker
    tracker_noise_position_m: float = 0.0005
    tracker_noise_angle_rad: float = 0.25 * math.pi / 180.0
    tracker_drift_m_per_sqrt_s: float = 0.0  # random walk of the position offset
    # per-run relative perturbation (std) of masses, stiffnesses, pretension, pulley radii, zeta
    param_jitter: float = 0.03

    def __post_init__(self) -> None:
        positive = (
            "length0_m", "cable_radius_m", "module1_mass_kg", "module2_mass_kg", "inertia_floor_kg",
            "bending_stiffness_nm_per_rad", "axial_stiffness_n_per_m", "cable_stiffness_n_per_m",
            "pretension_n", "pulley_radius_m", "servo_tau_s", "servo_rate_rad_per_s", "dt_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ConfigError(f"ArmParams.{name} must be a finite number > 0, got {value!r}")
        non_negative = (
            "sensor_offset_m", "sensor_mass_kg", "cable_damping_ns_per_m", "gravity_m_per_s2",
            "servo_noise_rad", "tracker_noise_position_m", "tracker_noise_angle_rad", "backlash_rad",
            "tracker_drift_m_per_sqrt_s", "servo_profile_velocity_rad_per_s", "servo_profile_acceleration_rad_per_s2",
        )
        for name in non_negative:
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise ConfigError(f"ArmParams.{name} must be a finite number >= 0, got {value!r}")
        if not 0.0 <= self.damping_ratio < 1.0:
            raise ConfigError(f"ArmParams.damping_ratio must be in [0, 1), got {self.damping_ratio!r}")
        if not 0.0 <= self.param_jitter <= 0.2:
            raise ConfigError(f"ArmParams.param_jitter must be in [0, 0.2], got {self.param_jitter!r}")
        if not (math.isfinite(self.servo_lower_rad) and math.isfinite(self.servo_upper_rad)
                and self.servo_upper_rad > self.servo_lower_rad):
            raise ConfigError(
                f"ArmParams.servo_upper_rad ({self.servo_upper_rad!r}) must be finite and above "
                f"servo_lower_rad ({self.servo_lower_rad!r})")
        if not self.servo_lower_rad <= self.initial_command_rad <= self.servo_upper_rad:
            raise ConfigError(
                f"ArmParams.initial_command_rad ({self.initial_command_rad!r}) must lie within the servo limits")
        if self.drive_play not in DRIVE_PLAYS:
            raise ConfigError(f"ArmParams.drive_play {self.drive_play!r} unknown; valid: {', '.join(DRIVE_PLAYS)}")
        if self.integrator not in INTEGRATORS:
            raise ConfigError(f"ArmParams.integrator {self.integrator!r} unknown; valid: {', '.join(INTEGRATORS)}")
        for name, low in (("transport_delay_ticks", 1), ("substeps", 1), ("tracker_latency_ticks", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not value >= low:
                raise ConfigError(f"ArmParams.{name} must be an integer >= {low}, got {value!r}")
        for name in ("mount_position_m", "mount_rotvec_rad"):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(v) for v in value):
                raise ConfigError(f"ArmParams.{name} must be 3 finite numbers, got {value!r}")

    @property
    def dead_time_ticks(self) -> int:
        """The chain's dead time, command to reported pose: transport + tracker latency (what a lag cut cuts)."""
        return self.transport_delay_ticks + self.tracker_latency_ticks

    @property
    def whole_lag_ticks(self) -> int:
        """The chain's whole input-output lag in ticks: its dead time plus the servo loop's time constant (the mean
        delay of a first-order lag), rounded - the horizon of a Smith predictor that knew the whole lag."""
        return self.dead_time_ticks + int(round(self.servo_tau_s / self.dt_s))

    def lag_cut(self) -> ArmParams:
        """The same arm with its dead time cut to one tick (``LAG_CUT``: transport 1, no tracker latency): the check
        that the delay, not the rest of the arm, is what makes the high gain fail."""
        return dataclasses.replace(self, **LAG_CUT)


@dataclass(frozen=True)
class ArmStep:
    """Result of one tick: the reported pose x_{k+1} (measured ``tracker_latency_ticks`` earlier), the arm's
    noise-free pose now, and the accepted command u_k."""

    pose: np.ndarray  # (6,) measured [position_m, rotvec_rad], world frame
    true_pose: np.ndarray  # (6,) noise-free pose
    applied_rad: np.ndarray  # (6,) command clipped to the servo limits


# ----------------------------------------------------------------------------------------------
# numba kernels (hot path)


@njit(cache=True)
def _mass_points(q, qd, length0, radius, sensor_offset, c1s, c2s, P, R, dP, dR, ddP, ddR, pts, J, hq):
    """Base-frame positions ``pts`` (3, 3), Jacobians ``J`` (3, 3, 6) and velocity-quadratic
    accelerations ``hq`` (3, 3) (= d2p/dt2 with q_ddot = 0) of the three mass points.

    Module evaluations e: 0 = module 1 at s = 1/2, 1 = module 1 at s = 1, 2 = module 2 at s = 1/2,
    3 = module 2 at s = 1. A point p1 + R1 s(q2) has J = [dp1 + dR1 s | R1 ds] and
    h = ddp1 + ddR1 s + 2 dR1[v] ds[v] + R1 dds (v: derivative along q_dot).
    """
    kin.module_eval(q[0], q[1], q[2], qd[0], qd[1], qd[2], length0, radius, 0.5, c1s, c2s, 0,
                     P, R, dP, dR, ddP, ddR)
    kin.module_eval(q[0], q[1], q[2], qd[0], qd[1], qd[2], length0, radius, 1.0, c1s, c2s, 1,
                     P, R, dP, dR, ddP, ddR)
    kin.module_eval(q[3], q[4], q[5], qd[3], qd[4], qd[5], length0, radius, 0.5, c1s, c2s, 2,
                     P, R, dP, dR, ddP, ddR)
    kin.module_eval(q[3], q[4], q[5], qd[3], qd[4], qd[5], length0, radius, 1.0, c1s, c2s, 3,
                     P, R, dP, dR, ddP, ddR)
    # point 0: module-1 midpoint, depends on q1 only
    for i in range(3):
        pts[0, i] = P[0, i]
        hq[0, i] = ddP[0, i]
        for k in range(3):
            J[0, i, k] = dP[0, k, i]
            J[0, i, 3 + k] = 0.0
    # point 1: module-2 midpoint (s = P[2]); point 2: sensor (s = P[3] + R[3] e_z offset)
    for j in range(1, 3):
        e = j + 1
        off = 0.0 if j == 1 else sensor_offset
        s0 = P[e, 0] + R[e, 0, 2] * off
        s1 = P[e, 1] + R[e, 1, 2] * off
        s2 = P[e, 2] + R[e, 2, 2] * off
        # ds along q_dot and dds (second derivative along q_dot) of the in-module-2 point
        v0 = dP[e, 3, 0] + dR[e, 3, 0, 2] * off
        v1 = dP[e, 3, 1] + dR[e, 3, 1, 2] * off
        v2 = dP[e, 3, 2] + dR[e, 3, 2, 2] * off
        w0 = ddP[e, 0] + ddR[e, 0, 2] * off
        w1 = ddP[e, 1] + ddR[e, 1, 2] * off
        w2 = ddP[e, 2] + ddR[e, 2, 2] * off
        for i in range(3):
            pts[j, i] = P[1, i] + R[1, i, 0] * s0 + R[1, i, 1] * s1 + R[1, i, 2] * s2
            hq[j, i] = (ddP[1, i] + ddR[1, i, 0] * s0 + ddR[1, i, 1] * s1 + ddR[1, i, 2] * s2
                        + 2.0 * (dR[1, 3, i, 0] * v0 + dR[1, 3, i, 1] * v1 + dR[1, 3, i, 2] * v2)
                        + R[1, i, 0] * w0 + R[1, i, 1] * w1 + R[1, i, 2] * w2)
            for k in range(3):
                J[j, i, k] = dP[1, k, i] + dR[1, k, i, 0] * s0 + dR[1, k, i, 1] * s1 + dR[1, k, i, 2] * s2
                c_2 = 0.0
                for m in range(3):
                    c_2 += R[1, i, m] * (dP[e, k, m] + dR[e, k, m, 2] * off)
                J[j, i, 3 + k] = c_2


@njit(cache=True)
def _cable_tension(q, qd, wind, wind_rate, A, path0, free0, rp, kc, cc, T, kt, ct):
    """T_i = max(0, k_c s_i + c_c s_dot_i) if s_i > 0 else 0, s_i = path0_i + (A q)_i - (free0_i - r_p u_i);
    kt_i = dT_i/ds_i and ct_i = dT_i/ds_dot_i (k_c, c_c on a cable that pulls, 0 on a slack one: the
    tangent the Newmark step linearises with).

    The cable law lives here: a friction state (Dahl / Bouc-Wen hysteresis per cable) would be a row of the
    packed state that this function advances and adds to T (its dT/ds into kt)."""
    for i in range(6):
        stretch = path0[i] - free0[i] + rp[i] * wind[i]
        rate = rp[i] * wind_rate[i]
        for k in range(6):
            stretch += A[i, k] * q[k]
            rate += A[i, k] * qd[k]
        kt[i] = 0.0
        ct[i] = 0.0
        if stretch > 0.0:
            t = kc[i] * stretch + cc[i] * rate
            if t > 0.0:
                T[i] = t
                kt[i] = kc[i]
                ct[i] = cc[i]
            else:
                T[i] = 0.0
        else:
            T[i] = 0.0


@njit(cache=True)
def _mass_matrix(J, masses, floor, M):
    """M = m_floor I + sum_j m_j J_j^T J_j (symmetric: lower triangle computed, then mirrored)."""
    for a in range(6):
        for b in range(a + 1):
            acc = floor if a == b else 0.0
            for j in range(3):
                for i in range(3):
                    acc += masses[j] * J[j, i, a] * J[j, i, b]
            M[a, b] = acc
            M[b, a] = acc


@njit(cache=True)
def _forces(q, qd, wind, wind_rate, geo, masses, g_base, k_diag, Dmat, A, path0, free0, rp, kc, cc, c1s, c2s, work,
            T):
    """M(q) into work[9] and F = -K q - D q_dot - A^T T + sum_j m_j J_j^T (g - h_j) into work[10] at
    (q, q_dot, winding); the tensions T and their tangents into work[12], work[13] (``_cable_tension``).

    ``geo`` = (L0, d, sensor offset, inertia floor); ``work`` = the preallocated scratch of ``_make_work``.
    """
    P, R, dP, dR, ddP, ddR, pts, J, hq, M, rhs, Lc, kt, ct, Keff = work
    _mass_points(q, qd, geo[0], geo[1], geo[2], c1s, c2s, P, R, dP, dR, ddP, ddR, pts, J, hq)
    _mass_matrix(J, masses, geo[3], M)
    _cable_tension(q, qd, wind, wind_rate, A, path0, free0, rp, kc, cc, T, kt, ct)
    for a in range(6):
        acc = -k_diag[a] * q[a]
        for b in range(6):
            acc -= Dmat[a, b] * qd[b] + A[b, a] * T[b]
        for j in range(3):
            for i in range(3):
                acc += masses[j] * J[j, i, a] * (g_base[i] - hq[j, i])
        rhs[a] = acc


@njit(cache=True)
def _accelerations(q, qd, wind, wind_rate, geo, masses, g_base, k_diag, Dmat, A, path0, free0, rp, kc, cc,
                   c1s, c2s, work, qdd, T):
    """q_ddot = M^-1 (-K q - D q_dot - A^T T + sum_j m_j J_j^T (g - h_j)) at (q, q_dot, u) (``_forces``)."""
    _forces(q, qd, wind, wind_rate, geo, masses, g_base, k_diag, Dmat, A, path0, free0, rp, kc, cc, c1s, c2s, work, T)
    cholesky_solve(work[9], work[10], work[11], qdd)


@njit(cache=True)
def _make_work():
    return (np.zeros((4, 3)), np.zeros((4, 3, 3)), np.zeros((4, 4, 3)), np.zeros((4, 4, 3, 3)),
            np.zeros((4, 3)), np.zeros((4, 3, 3)), np.zeros((3, 3)), np.zeros((3, 3, 6)), np.zeros((3, 3)),
            np.zeros((6, 6)), np.zeros(6), np.zeros((6, 6)), np.zeros(6), np.zeros(6), np.zeros((6, 6)))


@njit(cache=True)
def _measure(true_pose, position_noise, angle_noise, out):
    """Measured pose: p + noise; R_meas = exp([angle_noise]x) R_true, as a rotation vector."""
    Rt = np.empty((3, 3))
    Rn = np.empty((3, 3))
    kin.rotvec_to_matrix_kernel(true_pose[3:6], Rt)
    kin.rotvec_to_matrix_kernel(angle_noise, Rn)
    R = np.empty((3, 3))
    kin.mat3_mul(Rn, Rt, R)
    rv = np.empty(3)
    kin.matrix_to_rotvec_kernel(R, rv)
    for i in range(3):
        out[i] = true_pose[i] + position_noise[i]
        out[3 + i] = rv[i]


# Rows of the packed state ``Arm._state`` (N_STATE_ROWS, 6): the integrators' state, what the tick kernel reads and
# writes. A new mechanism adds its rows here, sets them in ``Arm.reset`` and advances them in ``_actuators`` (servo
# and drive) or ``_cable_tension`` (cables). S_DRIFT uses its first 3 entries.
(S_Q, S_QD, S_SERVO, S_WIND, S_WIND_RATE, S_TENSION, S_DRIFT, S_PROFILE_POSITION, S_PROFILE_VELOCITY,
 N_STATE_ROWS) = range(10)

# The tick kernel's packed parameters (set in ``Arm.reset``): ``Arm._scal`` (N_SCAL,) scalars, ``Arm._vec6``
# (N_VEC6, 6) one value per servo or configuration coordinate, ``Arm._vec3`` (N_VEC3, 3).
(SC_SUBSTEP_S, SC_SERVO_ALPHA, SC_SERVO_MAX_STEP, SC_LENGTH0, SC_RADIUS, SC_SENSOR_OFFSET, SC_INERTIA_FLOOR,
 SC_SERVO_NOISE, SC_DRIFT_STEP, SC_POSITION_NOISE, SC_ANGLE_NOISE, SC_HALF_PLAY, SC_PLAY_LAW, SC_PROFILE_VELOCITY,
 SC_PROFILE_ACCELERATION, N_SCAL) = range(16)
(V6_STIFFNESS, V6_PATH0, V6_FREE0, V6_PULLEY_RADIUS, V6_CABLE_STIFFNESS, V6_CABLE_DAMPING, V6_SERVO_LOWER,
 V6_SERVO_UPPER, N_VEC6) = range(9)
V3_MASSES, V3_GRAVITY_BASE, V3_BASE_POSITION, N_VEC3 = range(4)


@njit(cache=True)
def _profile_step(goal, position, velocity, h, v_max, a_max):
    """One substep of the Dynamixel's velocity profile toward ``goal`` from (``position``, ``velocity``); returns
    the new (position, velocity). The speed toward the goal is capped by the profile velocity v_max, by the speed
    from which a_max still stops at the goal, sqrt(2 a_max |e|), and by |e| / h (no overshoot within a substep); the
    velocity moves toward that target by at most a_max h (0 for v_max or a_max: infinite, as on the servo)."""
    err = goal - position
    speed = abs(err) / h
    if v_max > 0.0 and v_max < speed:
        speed = v_max
    if a_max > 0.0:
        brake = math.sqrt(2.0 * a_max * abs(err))
        if brake < speed:
            speed = brake
    target = speed if err >= 0.0 else -speed
    if a_max > 0.0:
        dv = target - velocity
        limit = a_max * h
        if dv > limit:
            dv = limit
        elif dv < -limit:
            dv = -limit
        velocity += dv
    else:
        velocity = target
    return position + velocity * h, velocity


@njit(cache=True)
def _actuators(state, target, wind_noise, h, scal, lower, upper, wind):
    """Advance servos and drive over one substep of length h, at its end write the cable winding ``wind``.

    Profile (``servo_profile_*``, when either is > 0): the goal g the position loop follows is the profile's
    position, which moves toward the target at most at the profile velocity and accelerates at most at the profile
    acceleration (``_profile_step``); without a profile g = target.
    Servo: u += clip(alpha (g - u), -rate h, rate h), alpha = 1 - exp(-h / tau), clipped to [lower,
    upper] (the first-order lag, exact over h, then the rate and position limits). The play between horn
    and cable (total width 2 b, b = half_play: the sheath friction and slack of a cable drive) makes the
    effective winding w lag the horn angle u by the lost motion delta = u - w, |delta| <= b:

    - dead zone (``play_law`` 0): w follows u only once u has moved b past it, w = clip(w, u - b, u + b);
    - Dahl (1), friction hysteresis with exponent 1 in the horn angle (Dahl 1968, as used for tendon-sheath
      drives): d delta / du = 1 - (delta / b) sgn(du), so delta approaches +-b exponentially with scale b.
      Exact over a substep's monotone du: delta' = sgn(du) b - (sgn(du) b - delta) exp(-|du| / b). No flat
      spot: the cable always moves with the horn, by a fraction 1 - delta sgn(du) / b of its motion.

    w_dot = (w - w_prev) / h. Cable winding = w + wind_noise (noise held over the tick).

    The servo block is the Dynamixel's P position loop with its PWM limit (``ArmParams``)."""
    alpha = scal[SC_SERVO_ALPHA]
    max_step = scal[SC_SERVO_MAX_STEP]
    half_play = scal[SC_HALF_PLAY]
    play_law = int(scal[SC_PLAY_LAW])
    v_max = scal[SC_PROFILE_VELOCITY]
    a_max = scal[SC_PROFILE_ACCELERATION]
    profiled = v_max > 0.0 or a_max > 0.0
    servo = state[S_SERVO]
    wind_state = state[S_WIND]
    wind_rate = state[S_WIND_RATE]
    profile_position = state[S_PROFILE_POSITION]
    profile_velocity = state[S_PROFILE_VELOCITY]
    for i in range(6):
        goal = target[i]
        if profiled:
            profile_position[i], profile_velocity[i] = _profile_step(goal, profile_position[i], profile_velocity[i], h,
                                                                     v_max, a_max)
            goal = profile_position[i]
        delta = alpha * (goal - servo[i])
        if delta > max_step:
            delta = max_step
        elif delta < -max_step:
            delta = -max_step
        new = servo[i] + delta
        if new > upper[i]:
            new = upper[i]
        elif new < lower[i]:
            new = lower[i]
        du = new - servo[i]
        servo[i] = new
        w = wind_state[i]
        if play_law == _DAHL and half_play > 0.0:
            lost = new - du - w  # delta before the step
            if du > 0.0:
                lost = half_play - (half_play - lost) * math.exp(-du / half_play)
            elif du < 0.0:
                lost = -half_play + (half_play + lost) * math.exp(du / half_play)
            w = new - lost
        elif w < new - half_play:
            w = new - half_play
        elif w > new + half_play:
            w = new + half_play
        wind_rate[i] = (w - wind_state[i]) / h
        wind_state[i] = w
        wind[i] = w + wind_noise[i]


@njit(cache=True)
def _advance_tick(integrator, state, target, wind_noise, n_sub, scal, vec6, masses, g_base, mats, c1s, c2s):
    """Integrate one tick in place: n_sub substeps of length h = dt / n_sub, each one actuator step
    (``_actuators``) then one mechanical step of the chosen integrator.

    Semi-implicit Euler (``"semi_implicit_euler"``)::

        q_dot += h q_ddot(q, q_dot, w);   q += h q_dot

    first order; explicit, so h must resolve the stiffest mode (``Arm.reset`` checks it).

    Newmark average acceleration (``"newmark"``; beta = 1/4, gamma = 1/2, the trapezoidal rule), one Newton
    iteration per substep from the explicit predictor, with the tangent of the stiff linear forces::

        q* = q + h q_dot + h^2/2 a,   v* = q_dot + h a                       (predictor, a = q_ddot at t)
        [M(q*) + h/2 (D + A^T diag(c_t) A) + h^2/4 (K + A^T diag(k_t) A)] da = F(q*, v*, w) - M(q*) a
        a += da,   q = q* + h^2/4 da,   q_dot = v* + h/2 da

    (k_t, c_t: k_c, c_c on the cables that pull at the predictor, else 0). Second order; unconditionally
    stable for the linear part, so h is set by accuracy, not by the 104 Hz axial mode; gravity, the Coriolis
    terms and the configuration dependence of M enter through the residual only. ``a`` is evaluated afresh at
    the start of each tick (the winding noise is redrawn there, so the force jumps). Its 60 s trajectories
    are compared with the 20-substep Euler one in ``tests/core/test_arm_integrators.py``.
    """
    h = scal[SC_SUBSTEP_S]
    geo = scal[SC_LENGTH0:SC_INERTIA_FLOOR + 1]
    k_diag, path0, free0 = vec6[V6_STIFFNESS], vec6[V6_PATH0], vec6[V6_FREE0]
    rp, kc, cc = vec6[V6_PULLEY_RADIUS], vec6[V6_CABLE_STIFFNESS], vec6[V6_CABLE_DAMPING]
    lower, upper = vec6[V6_SERVO_LOWER], vec6[V6_SERVO_UPPER]
    Dmat, A = mats[0], mats[1]
    q = state[S_Q]
    qd = state[S_QD]
    wind_rate = state[S_WIND_RATE]
    T = state[S_TENSION]
    work = _make_work()
    M, rhs, Lc, kt, ct, Keff = work[9], work[10], work[11], work[12], work[13], work[14]
    wind = np.zeros(6)
    acc = np.zeros(6)
    if integrator == _EULER:
        for _ in range(n_sub):
            _actuators(state, target, wind_noise, h, scal, lower, upper, wind)
            _accelerations(q, qd, wind, wind_rate, geo, masses, g_base, k_diag, Dmat, A, path0, free0, rp, kc, cc,
                           c1s, c2s, work, acc, T)
            for i in range(6):
                qd[i] += h * acc[i]
                q[i] += h * qd[i]
        return
    for i in range(6):
        wind[i] = state[S_WIND, i] + wind_noise[i]
    _accelerations(q, qd, wind, wind_rate, geo, masses, g_base, k_diag, Dmat, A, path0, free0, rp, kc, cc,
                   c1s, c2s, work, acc, T)
    qs = np.empty(6)
    vs = np.empty(6)
    res = np.empty(6)
    da = np.empty(6)
    half_h = 0.5 * h
    half_h2 = 0.5 * h * h
    quarter_h2 = 0.25 * h * h
    for _ in range(n_sub):
        for i in range(6):
            qs[i] = q[i] + h * qd[i] + half_h2 * acc[i]
            vs[i] = qd[i] + h * acc[i]
        _actuators(state, target, wind_noise, h, scal, lower, upper, wind)
        _forces(qs, vs, wind, wind_rate, geo, masses, g_base, k_diag, Dmat, A, path0, free0, rp, kc, cc, c1s, c2s,
                work, T)
        for a in range(6):
            r = rhs[a]
            for b in range(6):
                r -= M[a, b] * acc[b]
            res[a] = r
            for b in range(a + 1):  # lower triangle: all the Cholesky factorisation reads
                kab = quarter_h2 * k_diag[a] if a == b else 0.0
                cab = 0.0
                for c in range(6):
                    if kt[c] != 0.0 or ct[c] != 0.0:
                        aa = A[c, a] * A[c, b]
                        kab += quarter_h2 * kt[c] * aa
                        cab += ct[c] * aa
                Keff[a, b] = M[a, b] + half_h * (Dmat[a, b] + cab) + kab
        cholesky_solve(Keff, res, Lc, da)
        for i in range(6):
            acc[i] += da[i]
            q[i] = qs[i] + quarter_h2 * da[i]
            qd[i] = vs[i] + half_h * da[i]


@njit(cache=True)
def _tick(command, fifo, fifo_index, state, z, n_sub, integrator, scal, vec6, vec3, mats, base_R, series, out):
    """One tick k (arguments packed to keep the call cheap); returns the next FIFO index, or -1 if
    the arm state became non-finite.

    applied = clip(command, lower, upper) enters fifo[fifo_index]; the servo target for
    [t_k, t_{k+1}) is the entry written D - 1 ticks ago, fifo[(fifo_index + 1) % D]. Then integrate
    (``_advance_tick``) and write x_{k+1}: out = (applied, true pose, measured pose).
    z (15,) standard normals: [0:6] servo noise, [6:9] drift increment, [9:12] position noise,
    [12:15] angle noise; drift += s_drift z[6:9]; pose = measured(true, drift + s_pos z[9:12], s_ang z[12:15]).

    state: the rows S_*; scal, vec6, vec3: the packed parameters (SC_*, V6_*, V3_*); mats = (D, A); series = the PCC
    Taylor tables.
    """
    lower = vec6[V6_SERVO_LOWER]
    upper = vec6[V6_SERVO_UPPER]
    applied = out[0]
    n_fifo = fifo.shape[0]
    for i in range(6):
        applied[i] = min(max(command[i], lower[i]), upper[i])
        fifo[fifo_index, i] = applied[i]
    target = fifo[(fifo_index + 1) % n_fifo].copy()
    wind_noise = scal[SC_SERVO_NOISE] * z[0:6]
    _advance_tick(integrator, state, target, wind_noise, n_sub, scal, vec6, vec3[V3_MASSES], vec3[V3_GRAVITY_BASE],
                  mats, series[0],
                  series[1])
    if not (all_finite(state[S_Q]) and all_finite(state[S_QD])):
        return -1
    drift = state[S_DRIFT]
    for i in range(3):
        drift[i] += scal[SC_DRIFT_STEP] * z[6 + i]
    kin.tip_pose_kernel(state[S_Q], scal[SC_LENGTH0], scal[SC_RADIUS], scal[SC_SENSOR_OFFSET], base_R,
                        vec3[V3_BASE_POSITION], series[0], series[1], out[1])
    _measure(out[1], drift[:3] + scal[SC_POSITION_NOISE] * z[9:12], scal[SC_ANGLE_NOISE] * z[12:15], out[2])
    return (fifo_index + 1) % n_fifo


@njit(cache=True)
def _static_terms(q, wind, geo, masses, g_base, k_diag, A, path0, free0, rp, kc, fixed_tension, use_fixed,
                  c1s, c2s, grad):
    """Potential V(q; u) and its gradient dV/dq (the static generalised force, sign flipped).

    V = 1/2 sum k q^2 - sum_j m_j g . p_j + sum_i V_i, V_i = 1/2 k_c max(0, s_i)^2 (or, with
    ``use_fixed``, T_i path_i: a constant tension, used to find the rest state).
    """
    P, R, dP, dR, ddP, ddR, pts, J, hq = _make_work()[:9]
    zero = np.zeros(6)
    _mass_points(q, zero, geo[0], geo[1], geo[2], c1s, c2s, P, R, dP, dR, ddP, ddR, pts, J, hq)
    V = 0.0
    for a in range(6):
        V += 0.5 * k_diag[a] * q[a] * q[a]
        grad[a] = k_diag[a] * q[a]
    for j in range(3):
        for i in range(3):
            V -= masses[j] * g_base[i] * pts[j, i]
            for a in range(6):
                grad[a] -= masses[j] * g_base[i] * J[j, i, a]
    for i in range(6):
        path = path0[i]
        for k in range(6):
            path += A[i, k] * q[k]
        if use_fixed:
            t = fixed_tension[i]
            V += t * path
        else:
            stretch = path - free0[i] + rp[i] * wind[i]
            t = kc[i] * stretch if stretch > 0.0 else 0.0
            V += 0.5 * t * stretch if stretch > 0.0 else 0.0
        for a in range(6):
            grad[a] += A[i, a] * t
    return V


# ----------------------------------------------------------------------------------------------
# The arm


_N_JITTER = 26  # normals drawn at reset (always, so the noise streams do not depend on param_jitter)
_N_TICK_NOISE = 15  # per tick: 6 servo, 3 drift, 3 position, 3 angle


class Arm:
    """Simulated two-module soft arm: six servo commands in, a noisy 6-D tip pose out, 50 Hz.

    ``step(u_k)`` reads the command computed at tick k from x_k and returns x_{k+1}; the command
    reaches the servo targets during [t_{k+D-1}, t_{k+D}) (see the module docstring).
    """

    n_servos = 6

    def __init__(self, params: ArmParams = ArmParams(), seed: int = 0) -> None:  # noqa: B008 (frozen)
        if not isinstance(params, ArmParams):
            raise ConfigError(f"params must be ArmParams, got {type(params).__name__}")
        self.params = params
        self.seed = int(seed)
        self._integrator = INTEGRATORS.index(params.integrator)
        self.servo_lower_rad = np.full(6, params.servo_lower_rad)
        self.servo_upper_rad = np.full(6, params.servo_upper_rad)
        self.dt_s = params.dt_s
        self.dead_time_ticks = params.dead_time_ticks
        self._base_T = kin.base_transform(np.array(params.mount_position_m), np.array(params.mount_rotvec_rad))
        self._base_R = np.ascontiguousarray(self._base_T[:3, :3])
        self._base_p = np.ascontiguousarray(self._base_T[:3, 3])
        self._sigma = np.array([params.servo_noise_rad, params.tracker_drift_m_per_sqrt_s * math.sqrt(params.dt_s),
                                params.tracker_noise_position_m, params.tracker_noise_angle_rad])
        self._h = params.dt_s / params.substeps
        self._alpha = -math.expm1(-self._h / params.servo_tau_s)
        self._max_step = params.servo_rate_rad_per_s * self._h
        self._A = kin.actuation_matrix()
        L0 = params.length0_m
        self._path0 = np.concatenate([np.full(3, L0), np.full(3, 2.0 * L0)])
        self._geo = np.array([L0, params.cable_radius_m, params.sensor_offset_m, params.inertia_floor_kg])
        g_world = np.array([0.0, 0.0, -params.gravity_m_per_s2])
        self._g_base = self._base_T[:3, :3].T @ g_world  # the dynamics run in the base frame
        self.reset()

    # -- state ---------------------------------------------------------------------------------

    def reset(self) -> np.ndarray:
        """Start a run: re-seed, draw the per-run parameters, place the arm at its static equilibrium with
        every servo at ``initial_command_rad`` (0: the rest, cables at their pretension), fill the delay
        FIFO with that command and return x_0 (measured)."""
        p = self.params
        self._rng = np.random.default_rng(self.seed)
        z = np.clip(self._rng.standard_normal(_N_JITTER), -3.0, 3.0)
        f = 1.0 + p.param_jitter * z
        self._masses = np.array([p.module1_mass_kg, p.module2_mass_kg, p.sensor_mass_kg]) * f[0:3]
        k_b = p.bending_stiffness_nm_per_rad / p.cable_radius_m**2 * f[3:5]
        k_a = p.axial_stiffness_n_per_m * f[5:7]
        self._k_diag = np.array([k_b[0], k_b[0], k_a[0], k_b[1], k_b[1], k_a[1]])
        self._kc = p.cable_stiffness_n_per_m * f[7:13]
        self._rp = p.pulley_radius_m * f[13:19]
        self._pretension = p.pretension_n * f[19:25]
        self._zeta = min(p.damping_ratio * f[25], 0.99)
        self._cc = np.full(6, p.cable_damping_ns_per_m)
        self._free0 = np.zeros(6)
        self._D = np.zeros((6, 6))

        q_rest = self._newton_static(np.zeros(6), np.zeros(6), fixed=True)
        # l_i0 so that the stretch at rest is T_pre / k_c
        self._free0 = self._path0 + self._A @ q_rest - self._pretension / self._kc
        m0 = self.mass_matrix(q_rest)
        k_lin = self._static_hessian(q_rest, np.zeros(6))
        omega2, phi = scipy.linalg.eigh(k_lin, m0)
        if not np.all(omega2 > 0):
            raise NumericalError(f"rest state is not stable: eigenvalues {omega2}")
        omega = np.sqrt(omega2)
        self._D = m0 @ phi @ np.diag(2.0 * self._zeta * omega) @ phi.T @ m0
        self.modal_frequencies_hz = omega / (2.0 * np.pi)
        self.modal_shapes = phi
        # semi-implicit Euler with damping 2 zeta w is stable for (w h)^2 + 4 zeta w h < 4; keep a 2x margin
        # (Newmark's implicit step is stable at any h for the stiff linear forces: its substeps are set by accuracy)
        wh = omega[-1] * self._h
        if p.integrator == "semi_implicit_euler" and not wh * wh + 4.0 * self._zeta * wh < 2.0:
            wh_max = -2.0 * self._zeta + math.sqrt(4.0 * self._zeta**2 + 2.0)
            need = int(math.ceil(p.dt_s * omega[-1] / wh_max))
            raise ConfigError(
                f"ArmParams.substeps={p.substeps} is too few for the stiffest mode "
                f"({self.modal_frequencies_hz[-1]:.0f} Hz); use about {need}")

        # packed copies for the per-tick kernel (see ``_tick``)
        self._scal = np.empty(N_SCAL)
        self._scal[SC_SUBSTEP_S], self._scal[SC_SERVO_ALPHA], self._scal[SC_SERVO_MAX_STEP] = \
            self._h, self._alpha, self._max_step
        self._scal[SC_LENGTH0:SC_INERTIA_FLOOR + 1] = self._geo
        self._scal[SC_SERVO_NOISE:SC_ANGLE_NOISE + 1] = self._sigma
        self._scal[SC_HALF_PLAY] = 0.5 * p.backlash_rad
        self._scal[SC_PLAY_LAW] = float(DRIVE_PLAYS.index(p.drive_play))
        self._scal[SC_PROFILE_VELOCITY] = p.servo_profile_velocity_rad_per_s
        self._scal[SC_PROFILE_ACCELERATION] = p.servo_profile_acceleration_rad_per_s2
        self._vec6 = np.empty((N_VEC6, 6))
        for row, values in ((V6_STIFFNESS, self._k_diag), (V6_PATH0, self._path0), (V6_FREE0, self._free0),
                            (V6_PULLEY_RADIUS, self._rp), (V6_CABLE_STIFFNESS, self._kc), (V6_CABLE_DAMPING, self._cc),
                            (V6_SERVO_LOWER, self.servo_lower_rad), (V6_SERVO_UPPER, self.servo_upper_rad)):
            self._vec6[row] = values
        self._mats = np.stack([self._D, self._A])
        self._vec3 = np.empty((N_VEC3, 3))
        self._vec3[V3_MASSES], self._vec3[V3_GRAVITY_BASE], self._vec3[V3_BASE_POSITION] = \
            self._masses, self._g_base, self._base_p
        self._series = np.vstack([kin.C1_SERIES, kin.C2_SERIES])

        u_init = np.full(6, p.initial_command_rad)
        q_init = q_rest if p.initial_command_rad == 0.0 else self._newton_static(q_rest, u_init, fixed=False)
        self._state = np.zeros((N_STATE_ROWS, 6))  # rows S_*; velocities, rates, tensions, drift 0
        self._state[S_Q] = q_init
        self._state[S_SERVO] = u_init
        self._state[S_WIND] = u_init  # backlash centred: the cable sits in the middle of the play
        self._state[S_PROFILE_POSITION] = u_init  # the profile at rest on the start command
        self._fifo = np.tile(u_init, (p.transport_delay_ticks, 1))
        self._fifo_index = 0
        self._noise = np.empty((0, _N_TICK_NOISE))  # per-tick normals, drawn in blocks (see _tick_noise)
        self._noise_next = 0
        self.tick = 0
        self.q_rest = q_rest.copy()
        self.rest_pose = self.pose_of(q_rest)
        z = self._rng.standard_normal(6)
        true_pose = self._true_pose()
        measured = self._measured(true_pose, z[0:3], z[3:6])
        true_pose.flags.writeable = False
        # the tracker's latency: the poses measured and not yet reported, oldest first (the arm rests before tick 0)
        self._latency = np.tile(measured, (p.tracker_latency_ticks, 1))
        return measured

    @property
    def true_pose(self) -> np.ndarray:
        """The noise-free tip pose of the current state (that of the last returned measurement)."""
        out = self._true_pose()
        out.flags.writeable = False
        return out

    @property
    def initial_command_rad(self) -> np.ndarray:
        """The servo command the run started from (what the arm settled under at reset)."""
        return np.full(6, self.params.initial_command_rad)

    def step(self, command_rad: np.ndarray) -> ArmStep:
        """One 20 ms tick: accept u_k (clipped to the servo limits), integrate [t_k, t_{k+1}) with the
        servo target = the command applied at tick k - D + 1, return x_{k+1}.

        Raises InputError (state unchanged) for a wrong shape or a non-finite command.
        """
        try:
            u = np.array(command_rad, dtype=float)  # a writable C copy: one numba specialisation
        except (TypeError, ValueError) as exc:
            raise InputError(f"command_rad must be 6 numbers: {exc}") from exc
        if u.shape != (6,):
            raise InputError(f"command_rad must have shape (6,), got {u.shape}")
        if not all_finite(u):
            raise InputError(f"command_rad must be finite, got {u}")
        out = np.empty((3, 6))  # applied, true pose, measured pose
        index = _tick(u, self._fifo, self._fifo_index, self._state, self._tick_noise(), self.params.substeps,
                      self._integrator, self._scal, self._vec6, self._vec3, self._mats, self._base_R, self._series, out)
        if index < 0:
            raise NumericalError(f"arm state became non-finite at tick {self.tick}")
        self._fifo_index = index
        if self._latency.shape[0]:  # report the pose measured L ticks ago; this tick's joins the queue
            slot = self.tick % self._latency.shape[0]
            measured = self._latency[slot].copy()
            self._latency[slot] = out[2]
            out[2] = measured
        self.tick += 1
        out.flags.writeable = False
        return ArmStep(pose=out[2], true_pose=out[1], applied_rad=out[0])

    def _tick_noise(self) -> np.ndarray:
        """The tick's 15 standard normals. Drawn 256 ticks at a time: a Generator's standard_normal(n) is the
        same stream as n draws of one (no carried state), so the values are those of one draw per tick, and a
        block costs a fraction of 256 calls."""
        if self._noise_next == self._noise.shape[0]:
            self._noise = self._rng.standard_normal((256, _N_TICK_NOISE))
            self._noise_next = 0
        z = self._noise[self._noise_next]
        self._noise_next += 1
        return z

    # -- views and analysis -------------------------------------------------------------------

    @property
    def q(self) -> np.ndarray:
        """Configuration (dx1, dy1, dL1, dx2, dy2, dL2) in m (copy)."""
        return self._state[S_Q].copy()

    @property
    def q_dot(self) -> np.ndarray:
        """Configuration velocity in m/s (copy)."""
        return self._state[S_QD].copy()

    @property
    def servo_rad(self) -> np.ndarray:
        """Servo positions (the lagged, rate-limited state, without the servo noise), rad (copy)."""
        return self._state[S_SERVO].copy()

    @property
    def tension_n(self) -> np.ndarray:
        """Cable tensions at the last substep, N (copy)."""
        return self._state[S_TENSION].copy()

    def set_configuration(self, q: np.ndarray, q_dot: np.ndarray | None = None) -> None:
        """Place the arm at configuration q (m) with velocity q_dot (m/s, default 0); servos, FIFO,
        noise and tick are unchanged (for free-response studies and tests)."""
        qv = kin.as_vector(q, 6, "q")
        qdv = np.zeros(6) if q_dot is None else kin.as_vector(q_dot, 6, "q_dot")
        self._state[S_Q] = qv
        self._state[S_QD] = qdv

    def backbone_m(self, points_per_module: int = 10) -> np.ndarray:
        """(2n+1, 3) true backbone points in the world frame (base, then n per module)."""
        return kin.backbone_points_m(self._state[S_Q], self.params.length0_m, self.params.cable_radius_m,
                                     points_per_module, self._base_T)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q) = m_floor I + sum_j m_j J_j^T J_j (6x6)."""
        work = _make_work()
        qv = kin.as_vector(q, 6, "q")
        _mass_points(qv, np.zeros(6), self._geo[0], self._geo[1], self._geo[2], kin.C1_SERIES, kin.C2_SERIES,
                     *work[:9])
        M = np.empty((6, 6))
        _mass_matrix(work[7], self._masses, self._geo[3], M)
        return M

    def cable_tensions_n(self, q: np.ndarray, wind_rad: np.ndarray) -> np.ndarray:
        """Static cable tensions T_i = k_c max(0, path_i(q) - l_i0 + r_p u_i) at q with servos at u (N)."""
        stretch = (self._path0 + self._A @ kin.as_vector(q, 6, "q") - self._free0
                   + self._rp * kin.as_vector(wind_rad, 6, "wind_rad"))
        return self._kc * np.maximum(stretch, 0.0)

    def potential_j(self, q: np.ndarray, wind_rad: np.ndarray) -> float:
        """Elastic + gravity + cable potential energy at q with the servos at ``wind_rad`` (J)."""
        return self._static(kin.as_vector(q, 6, "q"), kin.as_vector(wind_rad, 6, "wind_rad"), fixed=False)[0]

    def energy_j(self) -> float:
        """Total mechanical energy 1/2 q_dot^T M q_dot + V(q; servo) of the current state (J)."""
        q, qd = self._state[S_Q], self._state[S_QD]
        M = self.mass_matrix(q)
        return 0.5 * float(qd @ M @ qd) + self.potential_j(q, self._state[S_SERVO])

    def dynamics(self, t: float, x: np.ndarray, u: np.ndarray, params: object = None) -> np.ndarray:
        """python-control signature: x = [q, q_dot] (12,), u = servo angles (6,) held; returns x_dot.

        Uses this run's realised parameters (``params`` is unused); no delay, no servo lag, no noise.
        """
        xv = kin.as_vector(x, 12, "x")
        uv = kin.as_vector(u, 6, "u")
        qdd = np.zeros(6)
        T = np.zeros(6)
        _accelerations(xv[:6].copy(), xv[6:].copy(), uv, np.zeros(6), self._geo, self._masses, self._g_base,
                       self._k_diag, self._D, self._A, self._path0, self._free0, self._rp, self._kc, self._cc,
                       kin.C1_SERIES, kin.C2_SERIES, _make_work(), qdd, T)
        return np.concatenate([xv[6:], qdd])

    def static_configuration(self, command_rad: np.ndarray, q_guess: np.ndarray | None = None) -> np.ndarray:
        """Static equilibrium q with the servos held at ``command_rad`` (clipped to the limits).

        Minimises V(q; u) by damped Newton from ``q_guess`` (default: the rest state).
        """
        u = kin.as_vector(command_rad, 6, "command_rad")
        u = np.clip(u, self.servo_lower_rad, self.servo_upper_rad)
        q0 = self.q_rest if q_guess is None else kin.as_vector(q_guess, 6, "q_guess")
        return self._newton_static(q0, u, fixed=False)

    def static_pose(self, command_rad: np.ndarray, q_guess: np.ndarray | None = None) -> np.ndarray:
        """True tip pose (6,) of the static equilibrium with the servos held at ``command_rad``."""
        return self.pose_of(self.static_configuration(command_rad, q_guess))

    def pose_of(self, q: np.ndarray) -> np.ndarray:
        """True world tip pose (6,) of configuration q."""
        return kin.tip_pose(q, self.params.length0_m, self.params.cable_radius_m, self.params.sensor_offset_m,
                            self._base_T)

    # -- internals ----------------------------------------------------------------------------

    def _true_pose(self) -> np.ndarray:
        """The noise-free tip pose, writable (kernels take writable arrays only, see ``core.linalg``)."""
        out = np.empty(6)
        kin.tip_pose_kernel(self._state[S_Q], self._geo[0], self._geo[1], self._geo[2], self._base_R, self._base_p,
                            kin.C1_SERIES, kin.C2_SERIES, out)
        return out

    def _measured(self, true_pose: np.ndarray, zp: np.ndarray, za: np.ndarray) -> np.ndarray:
        p = self.params
        out = np.empty(6)
        drift = self._state[S_DRIFT, :3]
        _measure(true_pose, drift + p.tracker_noise_position_m * zp, p.tracker_noise_angle_rad * za, out)
        out.flags.writeable = False
        return out

    def _static(self, q: np.ndarray, wind: np.ndarray, fixed: bool) -> tuple[float, np.ndarray]:
        grad = np.empty(6)
        V = _static_terms(q, wind, self._geo, self._masses, self._g_base, self._k_diag, self._A, self._path0,
                          self._free0, self._rp, self._kc, self._pretension, fixed, kin.C1_SERIES,
                          kin.C2_SERIES, grad)
        return V, grad

    def _static_hessian(self, q: np.ndarray, wind: np.ndarray, fixed: bool = False) -> np.ndarray:
        """Central-difference Hessian of V (symmetrised)."""
        eps = 1e-7
        H = np.empty((6, 6))
        for k in range(6):
            dq = np.zeros(6)
            dq[k] = eps
            H[:, k] = (self._static(q + dq, wind, fixed)[1] - self._static(q - dq, wind, fixed)[1]) / (2 * eps)
        return 0.5 * (H + H.T)

    def _newton_static(self, q0: np.ndarray, wind: np.ndarray, fixed: bool) -> np.ndarray:
        """Minimise V(q; wind) by Levenberg-damped Newton steps with a decrease test."""
        q = np.array(q0, dtype=float)
        V, g = self._static(q, wind, fixed)
        lam = 0.0
        for _ in range(200):
            if np.max(np.abs(g)) < 1e-9:
                return q
            H = self._static_hessian(q, wind, fixed)
            scale = np.max(np.abs(np.diag(H)))
            while True:
                try:
                    step = -np.linalg.solve(H + lam * scale * np.eye(6), g)
                except np.linalg.LinAlgError:
                    lam = max(10 * lam, 1e-6)
                    continue
                V_new, g_new = self._static(q + step, wind, fixed)
                if V_new <= V + 1e-12 * abs(V) or np.max(np.abs(g_new)) < 1e-9:
                    q, V, g = q + step, V_new, g_new
                    lam = lam / 10 if lam > 1e-9 else 0.0
                    break
                lam = max(10 * lam, 1e-6)
                if lam > 1e6:
                    raise NumericalError("static equilibrium search stalled")
        raise NumericalError(f"static equilibrium not found (|grad| = {np.max(np.abs(g)):.3g} N)")


def warm_up_kernels(params: ArmParams) -> None:
    """Step a throwaway arm once and draw its backbone, so the compiled kernels are loaded now.

    The first ``Arm.step`` of a process loads numba's cached kernels (tens of ms): a service that did not
    call this before declaring itself alive would run tick 1 of a real-time run late, and the command of
    tick 2 or 3 would count as late."""
    scratch = Arm(params, seed=0)
    scratch.reset()
    scratch.step(scratch.initial_command_rad)
    scratch.backbone_m()
