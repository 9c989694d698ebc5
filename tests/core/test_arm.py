"""The simulated arm against oracles: closed-form rest state and linearisation, the exact servo lag,
energy balance, a fitted free response, the exact delay, static equilibria reached by the dynamics,
the paper's workspace, noise statistics, determinism and input rejection."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import curve_fit, least_squares

from common.config import build
from common.errors import ConfigError, InputError
from core.plant.arm import (
    N_SCAL,
    N_STATE_ROWS,
    SC_HALF_PLAY,
    SC_PLAY_LAW,
    SC_PROFILE_ACCELERATION,
    SC_PROFILE_VELOCITY,
    SC_SERVO_ALPHA,
    SC_SERVO_MAX_STEP,
    Arm,
    ArmParams,
    ArmStep,
)


def actuator_scalars(alpha: float, max_step: float, half_play: float = 0.0, play_law: int = 0,
                     profile_velocity: float = 0.0, profile_acceleration: float = 0.0) -> np.ndarray:
    """The packed scalars ``_actuators`` reads (the rest of the tick kernel's are left NaN: unread here)."""
    scal = np.full(N_SCAL, np.nan)
    scal[SC_SERVO_ALPHA], scal[SC_SERVO_MAX_STEP], scal[SC_HALF_PLAY], scal[SC_PLAY_LAW] = alpha, max_step, \
        half_play, float(play_law)
    scal[SC_PROFILE_VELOCITY], scal[SC_PROFILE_ACCELERATION] = profile_velocity, profile_acceleration
    return scal


QUIET = dict(param_jitter=0.0, servo_noise_rad=0.0, tracker_noise_position_m=0.0, tracker_noise_angle_rad=0.0)
#: the arm these tests' closed forms are written for: an ideal drive over a full horn turn, starting at 0, the
#: design's damping, a stiff servo loop (30 ms), the paper's dead time without tracker latency, the 20-substep
#: reference integrator (the shipped defaults are the calibrated arm's)
REFERENCE_ARM = dict(servo_lower_rad=0.0, servo_upper_rad=2.0 * math.pi, initial_command_rad=0.0, backlash_rad=0.0,
                     damping_ratio=0.1, integrator="semi_implicit_euler", substeps=20, servo_tau_s=0.030,
                     transport_delay_ticks=7, tracker_latency_ticks=0)
#: the integrators as the tests run them: the 20-substep reference and the shipped one (ArmParams' default)
SCHEMES = {"euler20": dict(integrator="semi_implicit_euler", substeps=20), "newmark4": dict(integrator="newmark",
                                                                                            substeps=4)}


def arm_params(**kw) -> ArmParams:
    """The reference arm (:data:`REFERENCE_ARM`) with ``kw``."""
    return ArmParams(**{**REFERENCE_ARM, **kw})


def _quiet(**kw) -> ArmParams:
    return arm_params(**{**QUIET, **kw})


@pytest.fixture(params=list(SCHEMES))
def scheme(request) -> dict:
    """Run the test with each integrator: the physics below must not depend on the scheme."""
    return SCHEMES[request.param]


# --- parameters -------------------------------------------------------------------------------


@pytest.mark.parametrize("field, value", [
    ("length0_m", float("nan")), ("module1_mass_kg", -0.1), ("cable_stiffness_n_per_m", 0.0),
    ("transport_delay_ticks", 0), ("substeps", 0), ("param_jitter", 0.5), ("damping_ratio", 1.0),
    ("servo_upper_rad", -1.0), ("mount_position_m", (0.0, 0.0)), ("tracker_noise_position_m", -1e-3),
    ("dt_s", float("inf")), ("transport_delay_ticks", 2.0),
    # the lag chain: a negative tracker latency, a negative or non-finite profile
    ("tracker_latency_ticks", -1), ("tracker_latency_ticks", 1.5), ("servo_profile_velocity_rad_per_s", -1.0),
    ("servo_profile_acceleration_rad_per_s2", float("nan")),
    # the drive's mechanisms: a negative play (friction width), a servo speed limit or lag <= 0, an unknown law
    ("backlash_rad", -0.01), ("servo_rate_rad_per_s", 0.0), ("servo_tau_s", -0.03), ("drive_play", "coulomb"),
    ("cable_damping_ns_per_m", -1.0),
])
def test_params_validated(field, value):
    with pytest.raises(ConfigError, match=field):
        ArmParams(**{field: value})


def test_params_build_from_mapping():
    p = build(ArmParams, {"transport_delay_ticks": 3, "mount_rotvec_rad": [0.0, 0.0, 0.0]})
    assert p.transport_delay_ticks == 3 and p.mount_rotvec_rad == (0.0, 0.0, 0.0)
    with pytest.raises(ConfigError, match="transport_delay_tick"):
        build(ArmParams, {"transport_delay_tick": 3})


def test_too_few_substeps_is_a_config_error():
    with pytest.raises(ConfigError, match="substeps"):
        Arm(arm_params(substeps=2, integrator="semi_implicit_euler"))  # explicit at a 10 ms step: unstable
    Arm(arm_params(substeps=2, integrator="newmark"))  # implicit in the stiff forces: stable at any step
    with pytest.raises(ConfigError, match="integrator"):
        ArmParams(integrator="rk4")


# --- rest state and linearisation ---------------------------------------------------------------


def test_rest_state_matches_closed_form():
    """Straight hanging arm: k_a dL2 = (m2/2 + ms) g - 3 T0, k_a dL1 = (m1/2 + m2 + ms) g - 6 T0."""
    p = _quiet()
    arm = Arm(p)
    g, T0, ka = p.gravity_m_per_s2, p.pretension_n, p.axial_stiffness_n_per_m
    dl2 = ((p.module2_mass_kg / 2 + p.sensor_mass_kg) * g - 3 * T0) / ka
    dl1 = ((p.module1_mass_kg / 2 + p.module2_mass_kg + p.sensor_mass_kg) * g - 6 * T0) / ka
    np.testing.assert_allclose(arm.q_rest, [0, 0, dl1, 0, 0, dl2], atol=1e-12)
    z_tip = -(2 * p.length0_m + dl1 + dl2 + p.sensor_offset_m)
    x0 = arm.reset()
    np.testing.assert_allclose(x0, [0, 0, z_tip, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(arm.cable_tensions_n(arm.q, np.zeros(6)), T0, rtol=1e-9)
    # the rest is an equilibrium of the dynamics: it does not move
    for _ in range(10):
        out = arm.step(np.zeros(6))
    np.testing.assert_allclose(out.true_pose, x0, atol=1e-12)
    np.testing.assert_allclose(arm.tension_n, T0, rtol=1e-9)
    np.testing.assert_allclose(arm.dynamics(0.0, np.concatenate([arm.q_rest, np.zeros(6)]), np.zeros(6)), 0.0,
                               atol=1e-9)


@pytest.mark.parametrize("mount", [(0.0, 0.0, 0.0), (math.pi / 2, 0.0, 0.0)])
def test_other_mounts(mount):
    """Upright: closed-form compression, tip above the mount; horizontal: sags. Rest is an equilibrium."""
    p = _quiet(mount_rotvec_rad=mount, mount_position_m=(0.1, -0.2, 1.0))
    arm = Arm(p)
    for _ in range(50):
        out = arm.step(np.zeros(6))
    np.testing.assert_allclose(out.true_pose, arm.rest_pose, atol=1e-10)
    np.testing.assert_allclose(arm.backbone_m(3)[0], p.mount_position_m, atol=1e-15)
    g, T0, ka = p.gravity_m_per_s2, p.pretension_n, p.axial_stiffness_n_per_m
    if mount == (0.0, 0.0, 0.0):
        dl2 = (-(p.module2_mass_kg / 2 + p.sensor_mass_kg) * g - 3 * T0) / ka
        dl1 = (-(p.module1_mass_kg / 2 + p.module2_mass_kg + p.sensor_mass_kg) * g - 6 * T0) / ka
        z_tip = 1.0 + 2 * p.length0_m + dl1 + dl2 + p.sensor_offset_m
        np.testing.assert_allclose(arm.rest_pose, [0.1, -0.2, z_tip, 0, 0, 0], atol=1e-12)
    else:  # the base axis points along -y (R_x(pi/2) e_z); gravity bends the arm down
        assert arm.rest_pose[1] < -0.2 and arm.rest_pose[2] < 1.0 - 0.05


def test_linear_modes_match_hand_linearisation():
    """Zero gravity: M and K at the straight rest from hand-derived lumped-mass Jacobians."""
    p = _quiet(gravity_m_per_s2=0.0)
    arm = Arm(p)
    T0, ka, d, off = p.pretension_n, p.axial_stiffness_n_per_m, p.cable_radius_m, p.sensor_offset_m
    L1 = p.length0_m - 6 * T0 / ka
    L2 = p.length0_m - 3 * T0 / ka
    np.testing.assert_allclose(arm.q_rest, [0, 0, L1 - p.length0_m, 0, 0, L2 - p.length0_m], atol=1e-12)
    # x (and y) of each mass point per (dx1, dx2); z per (dL1, dL2)
    bend = {0: (L1 / 8, 0.0), 1: (L1 / 2 + L2 / 2, L2 / 8), 2: (L1 / 2 + L2 + off, L2 / 2 + off)}
    axial = {0: (0.5, 0.0), 1: (1.0, 0.5), 2: (1.0, 1.0)}
    masses = [p.module1_mass_kg, p.module2_mass_kg, p.sensor_mass_kg]
    M = p.inertia_floor_kg * np.eye(6)
    for j, m in enumerate(masses):
        C = np.zeros((3, 6))
        C[0, 0], C[0, 3] = np.array(bend[j]) / d
        C[1, 1], C[1, 4] = np.array(bend[j]) / d
        C[2, 2], C[2, 5] = axial[j]
        M += m * C.T @ C
    kb = p.bending_stiffness_nm_per_rad / d**2
    s = np.array([0, 2 * np.pi / 3, 4 * np.pi / 3])
    A1 = np.column_stack([-np.cos(s), -np.sin(s), np.ones(3)])
    A = np.block([[A1, np.zeros((3, 3))], [A1, A1]])
    K = np.diag([kb, kb, ka, kb, kb, ka]) + p.cable_stiffness_n_per_m * A.T @ A
    np.testing.assert_allclose(arm.mass_matrix(arm.q_rest), M, rtol=1e-12, atol=1e-12)
    w2 = np.sort(np.linalg.eigvals(np.linalg.solve(M, K)).real)
    np.testing.assert_allclose(arm.modal_frequencies_hz, np.sqrt(w2) / (2 * np.pi), rtol=1e-5)


def test_default_first_bending_mode_in_band():
    for params in (ArmParams(), arm_params()):  # the shipped arm and the reference arm
        for seed in range(3):
            f = Arm(params, seed=seed).modal_frequencies_hz
            assert 1.5 < f[0] <= f[1] < 3.0


# --- dynamics ------------------------------------------------------------------------------------


def _damped(t, a, zeta, f, phase, c):
    w = 2 * np.pi * f
    return a * np.exp(-zeta * w * t) * np.cos(w * np.sqrt(1 - zeta**2) * t + phase) + c


def test_free_response_decays_at_the_modal_frequency_and_damping(scheme):
    """Start in the first mode shape: a damped sinusoid with f1 and zeta; energy never increases."""
    p = _quiet(**scheme)
    arm = Arm(p)
    shape = arm.modal_shapes[:, 0]
    q0 = arm.q_rest + 1e-4 * shape / np.max(np.abs(shape))  # small: every cable stays taut
    arm.set_configuration(q0)
    tip0 = arm.pose_of(q0)[:3] - arm.rest_pose[:3]
    direction = tip0 / np.linalg.norm(tip0)
    energy = [arm.energy_j()]
    x = [tip0 @ direction]
    for _ in range(150):
        out = arm.step(np.zeros(6))
        energy.append(arm.energy_j())
        x.append((out.true_pose[:3] - arm.rest_pose[:3]) @ direction)
    assert np.all(np.diff(energy) <= 1e-15)
    assert energy[-1] < energy[0]
    t = np.arange(len(x)) * p.dt_s
    popt, _ = curve_fit(_damped, t, x, p0=[x[0], 0.1, 2.5, 0.0, 0.0])
    a, zeta, f, _, _ = popt
    assert f == pytest.approx(arm.modal_frequencies_hz[0], rel=0.01)
    assert zeta == pytest.approx(p.damping_ratio, rel=0.05)
    assert 1.5 < f * np.sqrt(1 - zeta**2) < 3.0


def test_large_free_response_after_servo_release(scheme):
    """Pull a cable, let go (servo back to 0, then held): energy decays, sway stays in the band."""
    arm = Arm(_quiet(**scheme))
    for _ in range(100):
        arm.step(np.array([1.5, 0, 0, 1.5, 0, 0]))
    for _ in range(arm.dead_time_ticks + 50):  # servo back at 0 (rate limit, then the lag): motion is free
        arm.step(np.zeros(6))
    assert np.all(arm.servo_rad < 1e-9)
    energy = [arm.energy_j()]
    x = []
    for _ in range(150):
        x.append(arm.step(np.zeros(6)).true_pose[0])
        energy.append(arm.energy_j())
    assert np.all(np.diff(energy) <= 1e-15)
    assert energy[-1] - arm.potential_j(arm.q_rest, np.zeros(6)) < 0.1 * (energy[0] - energy[-1])
    xc = np.array(x) - arm.rest_pose[0]
    crossings = np.flatnonzero(np.diff(np.sign(xc[:100])) != 0)
    f = (len(crossings) - 1) / 2 / ((crossings[-1] - crossings[0]) * arm.dt_s)
    assert 1.5 < f < 3.0


def _undamped_energy_spread(**scheme) -> float:
    """(max - min) / oscillation energy over 2 s of an undamped swing; cables kept taut (30 N pretension, so
    no slack kinks)."""
    arm = Arm(_quiet(damping_ratio=0.0, pretension_n=30.0, **scheme))
    q0 = arm.q_rest + np.array([0.004, 0.002, 0.0, -0.003, 0.001, 0.0])
    arm.set_configuration(q0, np.array([0.0, 0.05, 0.01, 0.08, 0.0, -0.01]))
    e_rest = arm.potential_j(arm.q_rest, np.zeros(6))
    e = [arm.energy_j()]
    for _ in range(100):
        arm.step(np.zeros(6))
        e.append(arm.energy_j())
        assert np.min(arm.tension_n) > 10.0
    e = np.array(e)
    return float((e.max() - e.min()) / (e[0] - e_rest))


@pytest.mark.parametrize("integrator, substeps, bounds", [
    ("semi_implicit_euler", (20, 320), (0.08, 0.005)),  # first order: 16x shorter steps, 16x less error
    ("newmark", (4, 16), (0.03, 0.002)),  # second order: 4x shorter steps, 16x less error
])
def test_energy_conserved_without_damping(integrator, substeps, bounds):
    """zeta = 0: the integrator's energy error shrinks with its order. Measured spreads: Euler 4.6 % at 20
    substeps, 0.29 % at 320; Newmark 1.4 % at 4, 0.08 % at 16. Without the Coriolis term the model is not a
    Lagrangian and the error levels off at ~1 % instead (checked by mutation: Euler's spread 3.3 % -> 1.2 %
    for 20 -> 320 substeps)."""
    spread = [_undamped_energy_spread(integrator=integrator, substeps=n) for n in substeps]
    assert spread[0] < bounds[0]
    assert spread[1] < bounds[1]
    assert spread[0] / spread[1] > 10  # 16 expected for both


def test_held_command_settles_at_the_static_equilibrium(scheme):
    arm = Arm(_quiet(**scheme))
    u = np.array([1.0, 0.5, 0.2, 0.8, 0.3, 0.6])
    for _ in range(400):
        out = arm.step(u)
    np.testing.assert_allclose(out.true_pose, arm.static_pose(u), atol=1e-6)
    np.testing.assert_allclose(arm.static_pose(np.zeros(6)), arm.rest_pose, atol=1e-12)


# --- timing: servo lag and the delay FIFO -------------------------------------------------------


@pytest.mark.parametrize("delay", [1, 3, 7])
def test_delay_is_exactly_d_ticks(delay, scheme):
    """A command change at tick k leaves x_1..x_{k+D-1} bit-identical and changes x_{k+D}."""
    k = 4
    p = arm_params(transport_delay_ticks=delay, **scheme)  # with noise and jitter: both arms share the seed
    ref, arm = Arm(p, seed=5), Arm(p, seed=5)
    np.testing.assert_array_equal(ref.reset(), arm.reset())
    u0 = np.full(6, 0.0)
    u1 = np.full(6, 0.5)
    for tick in range(k + delay + 5):
        a = ref.step(u0)
        b = arm.step(u1 if tick >= k else u0)
        assert arm.tick == tick + 1
        np.testing.assert_array_equal(b.applied_rad, u1 if tick >= k else u0)
        returned = tick + 1  # step at tick `tick` returns x_{tick+1}
        if returned < k + delay:
            np.testing.assert_array_equal(a.true_pose, b.true_pose)
            np.testing.assert_array_equal(a.pose, b.pose)
            np.testing.assert_array_equal(ref.servo_rad, arm.servo_rad)
        else:
            assert np.max(np.abs(a.true_pose - b.true_pose)) > 0.0
    assert np.max(np.abs(a.true_pose[:3] - b.true_pose[:3])) > 1e-4  # a real response 5 ticks later


def test_servo_first_order_lag_is_exact(scheme):
    """Small step (rate limit inactive): after one tick u = du (1 - exp(-dt / tau)), then the lag."""
    p = _quiet(**scheme)
    arm = Arm(p)
    du = 0.05
    for _ in range(p.transport_delay_ticks - 1):
        arm.step(np.full(6, du))
        np.testing.assert_array_equal(arm.servo_rad, 0.0)
    for n in range(1, 5):
        arm.step(np.full(6, du))
        np.testing.assert_allclose(arm.servo_rad, du * (1 - math.exp(-n * p.dt_s / p.servo_tau_s)), rtol=1e-12)


def test_servo_rate_and_position_limits():
    p = _quiet()
    arm = Arm(p)
    big = np.array([100.0, -5.0, 3.0, 1e9, -1e9, 7.0])
    out = arm.step(big)
    np.testing.assert_array_equal(out.applied_rad, np.clip(big, p.servo_lower_rad, p.servo_upper_rad))
    prev = arm.servo_rad
    max_per_tick = p.servo_rate_rad_per_s * p.dt_s
    moved_at_rate = 0
    for _ in range(150):
        arm.step(big)
        s = arm.servo_rad
        assert np.all(s >= p.servo_lower_rad) and np.all(s <= p.servo_upper_rad)
        assert np.all(np.abs(s - prev) <= max_per_tick * (1 + 1e-12))
        moved_at_rate += int(np.isclose(abs(s[0] - prev[0]), max_per_tick, rtol=1e-9))
        prev = s
    assert moved_at_rate >= 50  # the upper limit (2 pi) is ~65 ticks away at 4.8 rad/s
    np.testing.assert_allclose(arm.servo_rad, out.applied_rad, atol=1e-9)


# --- workspace -------------------------------------------------------------------------------------


def _reach(arm: Arm, target: np.ndarray, hold_orientation: bool) -> tuple[np.ndarray, np.ndarray]:
    """Servo angles inside the limits whose static pose hits the target (least squares)."""
    guess = [arm.q_rest]

    def residual(u: np.ndarray) -> np.ndarray:
        q = arm.static_configuration(u, guess[0])
        guess[0] = q
        pose = arm.pose_of(q)
        r = pose[:3] - target[:3]
        return np.concatenate([r, pose[3:] - target[3:]]) if hold_orientation else r

    mid = 0.5 * (arm.servo_lower_rad + arm.servo_upper_rad)
    sol = least_squares(residual, mid, bounds=(arm.servo_lower_rad, arm.servo_upper_rad), diff_step=1e-4,
                        xtol=1e-12, ftol=1e-12, gtol=1e-12)
    return sol.x, arm.static_configuration(sol.x)


def test_workspace_contains_the_paper_circle_at_mid_height():
    """5 cm circle around the vertical axis at mid vertical range: reachable with margin (6 cm by
    position; 5 cm with the rest orientation held and every cable taut)."""
    arm = Arm(arm_params(param_jitter=0.0))
    rest = arm.rest_pose
    top = arm.static_pose(arm.servo_upper_rad)
    assert top[2] - rest[2] > 0.04  # the vertical range on the axis
    z_mid = 0.5 * (rest[2] + top[2])
    for angle in np.linspace(0, 2 * np.pi, 4, endpoint=False):
        target = np.array([0.06 * np.cos(angle), 0.06 * np.sin(angle), z_mid, *rest[3:]])
        u, q = _reach(arm, target, hold_orientation=False)
        np.testing.assert_allclose(arm.pose_of(q)[:3], target[:3], atol=1e-6)
        assert np.all(u > arm.servo_lower_rad + 0.5) and np.all(u < arm.servo_upper_rad - 0.5)
    for angle in np.linspace(0, 2 * np.pi, 3, endpoint=False) + 0.3:
        target = np.array([0.05 * np.cos(angle), 0.05 * np.sin(angle), z_mid, *rest[3:]])
        u, q = _reach(arm, target, hold_orientation=True)
        np.testing.assert_allclose(arm.pose_of(q), target, atol=1e-6)
        assert np.min(arm.cable_tensions_n(q, u)) > 1.0


# --- measurement -----------------------------------------------------------------------------------


def test_tracker_noise_statistics():
    p = arm_params(param_jitter=0.0)
    arm = Arm(p, seed=2)
    dp, da = [], []
    for _ in range(800):
        out = arm.step(np.zeros(6))
        dp.append(out.pose[:3] - out.true_pose[:3])
        da.append(out.pose[3:] - out.true_pose[3:])  # small rotations near identity compose additively
    dp, da = np.array(dp), np.array(da)
    np.testing.assert_allclose(dp.std(axis=0), p.tracker_noise_position_m, rtol=0.08)
    np.testing.assert_allclose(da.std(axis=0), p.tracker_noise_angle_rad, rtol=0.08)
    assert np.all(np.abs(dp.mean(axis=0)) < 4 * p.tracker_noise_position_m / np.sqrt(800))


def test_tracker_drift_is_a_random_walk():
    p = _quiet(tracker_drift_m_per_sqrt_s=1e-3)
    arm = Arm(p)
    offsets = np.array([(s.pose - s.true_pose)[:3] for s in (arm.step(np.zeros(6)) for _ in range(600))])
    np.testing.assert_allclose(np.diff(offsets, axis=0).std(), 1e-3 * np.sqrt(p.dt_s), rtol=0.08)


def test_backbone_ends_at_the_tip():
    arm = Arm(arm_params())
    for _ in range(30):
        out = arm.step(np.array([2.0, 0.0, 0.5, 0.0, 1.0, 0.0]))
    pts = arm.backbone_m(5)
    assert pts.shape == (11, 3)
    np.testing.assert_allclose(pts[0], arm.params.mount_position_m, atol=1e-15)
    assert np.linalg.norm(out.true_pose[:3] - pts[-1]) == pytest.approx(arm.params.sensor_offset_m, rel=1e-12)


# --- determinism and input validation --------------------------------------------------------------


def _run(arm: Arm, n: int = 40) -> list[ArmStep]:
    rng = np.random.default_rng(0)
    return [arm.step(rng.uniform(0, 3, 6)) for _ in range(n)]


def test_same_seed_same_run_and_reset_replays():
    a, b = Arm(arm_params(), seed=3), Arm(arm_params(), seed=3)
    ra, rb = _run(a), _run(b)
    for x, y in zip(ra, rb, strict=True):
        np.testing.assert_array_equal(x.pose, y.pose)
        np.testing.assert_array_equal(x.true_pose, y.true_pose)
    x0 = a.reset()
    assert a.tick == 0
    np.testing.assert_array_equal(x0, b.reset())
    for x, y in zip(_run(a), ra, strict=True):
        np.testing.assert_array_equal(x.pose, y.pose)


def test_different_seed_different_noise_and_parameters():
    a, b = Arm(arm_params(), seed=3), Arm(arm_params(), seed=4)
    assert not np.array_equal(a.rest_pose, b.rest_pose)  # per-run parameter jitter
    assert not np.allclose(a.modal_frequencies_hz, b.modal_frequencies_hz, rtol=1e-6)
    ra, rb = _run(a), _run(b)
    noise_a = np.array([s.pose - s.true_pose for s in ra])
    noise_b = np.array([s.pose - s.true_pose for s in rb])
    assert np.abs(np.corrcoef(noise_a[:, 0], noise_b[:, 0])[0, 1]) < 0.5
    # without jitter and noise the seed does not matter
    np.testing.assert_array_equal(Arm(_quiet(), seed=1).reset(), Arm(_quiet(), seed=2).reset())


@pytest.mark.parametrize("bad", [np.zeros(5), np.zeros((6, 1)), np.array([0, 0, np.nan, 0, 0, 0]),
                                 np.array([np.inf, 0, 0, 0, 0, 0]), "abcdef", None, [1, 2, 3, 4, 5, "x"]])
def test_bad_command_rejected_and_state_unchanged(bad, scheme):
    clean, arm = Arm(arm_params(**scheme), seed=8), Arm(arm_params(**scheme), seed=8)
    u = np.full(6, 1.2)
    for _ in range(3):
        clean.step(u)
        arm.step(u)
    with pytest.raises(InputError):
        arm.step(bad)
    assert arm.tick == clean.tick == 3
    np.testing.assert_array_equal(arm.q, clean.q)
    for _ in range(10):  # FIFO, servo, rng and arm state all as if the bad call never happened
        a, b = clean.step(u), arm.step(u)
        np.testing.assert_array_equal(a.pose, b.pose)


def test_step_outputs_are_read_only():
    out = Arm(arm_params()).step(np.zeros(6))
    for arr in (out.pose, out.true_pose, out.applied_rad):
        assert arr.shape == (6,)
        with pytest.raises(ValueError):
            arr[0] = 1.0


def test_backlash_is_a_play_of_the_configured_width(scheme):
    """With play b, a servo excursion of du moves the cable by max(0, du - b/2): the arm with play and a
    command pi + du ends where the ideal arm commanded pi + (du - b/2) ends; reversing inside the play
    moves nothing."""
    import math

    quiet = dict(param_jitter=0.0, tracker_noise_position_m=0.0, tracker_noise_angle_rad=0.0, servo_noise_rad=0.0,
                 initial_command_rad=math.pi)
    play = Arm(arm_params(backlash_rad=0.4, **quiet, **scheme))
    ideal = Arm(arm_params(**quiet, **scheme))
    x0 = play.reset()
    ideal.reset()
    u = np.full(6, math.pi)

    def settle(arm, command):
        for _ in range(400):  # 8 s: the damped transients have died out to well below 1e-7 m
            st = arm.step(command)
        return st.true_pose

    u_small = u.copy()
    u_small[1] += 0.15  # inside the half play of 0.2: nothing moves
    np.testing.assert_allclose(settle(play, u_small), x0, atol=1e-12)
    u_big = u.copy()
    u_big[1] += 0.5
    u_equiv = u.copy()
    u_equiv[1] += 0.3
    np.testing.assert_allclose(settle(play, u_big), settle(ideal, u_equiv), atol=1e-7)
    back = u.copy()
    back[1] += 0.2  # 0.3 back from 0.5: still inside the play
    np.testing.assert_allclose(settle(play, back), settle(ideal, u_equiv), atol=1e-7)


def test_dahl_play_follows_its_closed_form(scheme):
    """Dahl drive play (b = half the play): from delta = 0 a monotone horn motion U leaves the cable behind by
    delta = b (1 - exp(-U / b)) (d delta / du = 1 - delta / b), so the arm settles where the ideal arm commanded
    pi + U - delta settles; and cycled between -A and +A the lost motion turns at +-b tanh(A / b)."""
    import math

    from core.plant.arm import S_SERVO, S_WIND, _actuators

    quiet = dict(param_jitter=0.0, tracker_noise_position_m=0.0, tracker_noise_angle_rad=0.0, servo_noise_rad=0.0,
                 initial_command_rad=math.pi)
    b = 0.2
    play = Arm(arm_params(backlash_rad=2 * b, drive_play="dahl", **quiet, **scheme))
    ideal = Arm(arm_params(**quiet, **scheme))
    play.reset()
    ideal.reset()

    def settle(arm, command):
        for _ in range(400):
            st = arm.step(command)
        return st.true_pose

    u = np.full(6, math.pi)
    u_big, u_equiv = u.copy(), u.copy()
    u_big[1] += 0.5
    u_equiv[1] += 0.5 - b * (1.0 - math.exp(-0.5 / b))
    np.testing.assert_allclose(settle(play, u_big), settle(ideal, u_equiv), atol=1e-7)

    # the kernel alone, cycled: u = A sin(2 pi t), many small substeps
    amplitude = 0.3
    state = np.zeros((N_STATE_ROWS, 6))
    wind = np.zeros(6)
    zeros, lower, upper = np.zeros(6), np.full(6, -10.0), np.full(6, 10.0)
    turns = []
    for n in range(1, 12001):  # six cycles: the start's transient decays by exp(-4 A / b) a cycle
        target = np.full(6, amplitude * math.sin(2 * math.pi * n / 2000))
        _actuators(state, target, zeros, 1e-3, actuator_scalars(1.0, 1e9, b, 1), lower, upper, wind)  # u = target
        if n % 2000 == 500 and n > 2000:  # u at +A after the first cycle
            turns.append(state[S_SERVO, 0] - state[S_WIND, 0])
    assert len(turns) == 5 and turns[-1] == pytest.approx(b * math.tanh(amplitude / b), rel=1e-6)


def test_drive_play_law_is_validated():
    from common.errors import ConfigError

    with pytest.raises(ConfigError, match="drive_play"):
        ArmParams(drive_play="coulomb")


def test_servo_step_response_follows_its_loop_equation():
    """The servo's position loop (``_actuators``): du/dt = (target - u) / tau while that is below the rate limit,
    else the limit. A small step is the exponential u(t) = target - step exp(-t / tau) at every substep; a large
    one first ramps at the rate limit until the remaining error is rate * tau, then decays exponentially."""
    import math

    from core.plant.arm import S_SERVO, _actuators

    tau, rate, h = 0.045, 4.8, 1e-3
    scal = actuator_scalars(1.0 - math.exp(-h / tau), rate * h)
    zeros, lower, upper, wind = np.zeros(6), np.full(6, -10.0), np.full(6, 10.0), np.zeros(6)

    state = np.zeros((N_STATE_ROWS, 6))
    target = np.full(6, 0.1)  # 0.1 / tau = 2.2 rad/s < 4.8: never rate limited
    for n in range(1, 201):
        _actuators(state, target, zeros, h, scal, lower, upper, wind)
        assert state[S_SERVO, 0] == pytest.approx(0.1 * (1.0 - math.exp(-n * h / tau)), rel=1e-12)

    state = np.zeros((N_STATE_ROWS, 6))
    target = np.full(6, 1.0)
    ramp_end_s = (1.0 - rate * tau) / rate  # the error reaches rate * tau: the lag takes over
    for n in range(1, 401):
        _actuators(state, target, zeros, h, scal, lower, upper, wind)
        t = n * h
        if t <= ramp_end_s - 2 * h:
            assert state[S_SERVO, 0] == pytest.approx(rate * t, rel=1e-12)
        elif t >= ramp_end_s + 2 * h:
            # exponential from the end of the ramp (within the one substep where the two laws hand over)
            expected = 1.0 - rate * tau * math.exp(-(t - ramp_end_s) / tau)
            assert state[S_SERVO, 0] == pytest.approx(expected, abs=rate * h * h / tau)


# --- the lag chain: tracker latency, the servo's velocity profile, the lag cut -------------------------------------


@pytest.mark.parametrize("latency", [1, 3])
def test_tracker_latency_reports_the_pose_measured_that_many_ticks_earlier(latency, scheme):
    """With L ticks of tracker latency the pose returned at tick k is, to the bit, the pose the arm without it
    returned at tick k - L (the same seed: the same noise); before that, the pose measured at rest (reset's)."""
    commands = [np.full(6, 0.3 * math.sin(0.2 * k)) for k in range(30)]
    plain, late = Arm(arm_params(**scheme), seed=2), Arm(arm_params(tracker_latency_ticks=latency, **scheme), seed=2)
    x0 = plain.reset()
    np.testing.assert_array_equal(late.reset(), x0)
    sent = [plain.step(u) for u in commands]
    got = [late.step(u) for u in commands]
    for k, step in enumerate(got):
        np.testing.assert_array_equal(step.pose, sent[k - latency].pose if k >= latency else x0)
        np.testing.assert_array_equal(step.true_pose, sent[k].true_pose)  # the truth is the arm's now
    assert late.dead_time_ticks == late.params.transport_delay_ticks + latency


def test_dead_time_is_transport_plus_latency_and_the_lag_cut_leaves_one_tick():
    p = ArmParams(transport_delay_ticks=7, tracker_latency_ticks=6, servo_tau_s=0.35)
    assert p.dead_time_ticks == 13
    assert p.whole_lag_ticks == 13 + 18  # 0.35 s of servo loop: its mean delay, 17.5 ticks, rounded
    cut = p.lag_cut()
    assert (cut.transport_delay_ticks, cut.tracker_latency_ticks, cut.dead_time_ticks) == (1, 0, 1)
    assert cut.servo_tau_s == p.servo_tau_s  # the servo's own loop is not a delay: it stays


def _trapezoid(t: float, goal: float, v_max: float, a_max: float) -> float:
    """Closed form of a rest-to-rest trapezoidal move of ``goal`` (> v_max^2 / a_max, so it cruises)."""
    t1 = v_max / a_max
    t_total = goal / v_max + t1
    if t <= t1:
        return 0.5 * a_max * t * t
    if t <= t_total - t1:
        return 0.5 * a_max * t1 * t1 + v_max * (t - t1)
    if t <= t_total:
        return goal - 0.5 * a_max * (t_total - t) ** 2
    return goal


def test_servo_profile_is_the_trapezoid_of_its_velocity_and_acceleration():
    """Dynamixel's profile (``_profile_step``): from rest, a step of the goal is reached along the trapezoid of the
    profile velocity and acceleration - accelerate at A to V, cruise, brake at A onto the goal - within the
    substep's discretisation (a few A h^2 per braking step); a goal changed mid-move keeps the velocity
    continuous (velocity override: no step larger than A h)."""
    from core.plant.arm import S_PROFILE_POSITION, S_PROFILE_VELOCITY, S_SERVO, _actuators

    h, v_max, a_max, goal = 1e-4, 2.0, 10.0, 1.0
    scal = actuator_scalars(1.0, 1e9, profile_velocity=v_max, profile_acceleration=a_max)  # alpha 1: u = goal
    zeros, lower, upper, wind = np.zeros(6), np.full(6, -10.0), np.full(6, 10.0), np.zeros(6)
    state = np.zeros((N_STATE_ROWS, 6))
    worst, v_prev = 0.0, 0.0
    for n in range(1, 9001):  # 0.9 s: the move takes 0.7 s
        _actuators(state, np.full(6, goal), zeros, h, scal, lower, upper, wind)
        worst = max(worst, abs(state[S_PROFILE_POSITION, 0] - _trapezoid(n * h, goal, v_max, a_max)))
        assert abs(state[S_PROFILE_VELOCITY, 0] - v_prev) <= a_max * h * (1 + 1e-12)
        assert abs(state[S_PROFILE_VELOCITY, 0]) <= v_max * (1 + 1e-12)
        v_prev = state[S_PROFILE_VELOCITY, 0]
        assert state[S_SERVO, 0] == state[S_PROFILE_POSITION, 0]  # the position loop follows the profile
    assert worst < 5e-4  # of a 1 rad move
    assert state[S_PROFILE_POSITION, 0] == pytest.approx(goal, abs=1e-9) and state[S_PROFILE_VELOCITY, 0] == 0.0
    # velocity override: reverse the goal while cruising; the velocity turns at A, never jumps
    state = np.zeros((N_STATE_ROWS, 6))
    v_prev = 0.0
    for n in range(1, 6001):
        _actuators(state, np.full(6, goal if n < 3000 else -goal), zeros, h, scal, lower, upper, wind)
        assert abs(state[S_PROFILE_VELOCITY, 0] - v_prev) <= a_max * h * (1 + 1e-12)
        v_prev = state[S_PROFILE_VELOCITY, 0]
    assert v_prev < 0.0  # on its way to the new goal

