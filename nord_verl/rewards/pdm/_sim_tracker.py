"""Batch LQR tracker of the PDM simulation (specs/pdm_score.md §4.2-4.3).

Velocity and curvature profiles are fitted once per reference by regularised least squares
(solved with the Moore-Penrose pseudo-inverse, as the official code does); each step then
issues an acceleration and a steering-rate command.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from nord_verl.rewards.pdm._sim_config import LQRConfig, StateIndex
from nord_verl.rewards.pdm.angles import normalize_angle


def _profile(initial: np.ndarray, derivatives: np.ndarray, dt: float) -> np.ndarray:
    """[G], [G, M] -> [G, M + 1]: initial value followed by its Euler integration."""
    cumsum = np.cumsum(derivatives * dt, axis=-1)
    return initial[:, None] + np.pad(cumsum, [(0, 0), (1, 0)])


@lru_cache(maxsize=8)
def _jerk_regulariser(num_displacements: int) -> np.ndarray:
    """R^T R of the official jerk penalty on z = [v0, a_0 ... a_{M-2}]. [M, M]

    The official `_make_banded_difference_matrix` writes +I shifted right, then -I over the
    first columns, which overwrites every +1 except the last. So R is not a first difference:
    it is -a_k for k < M-3, plus (a_{M-2} - a_{M-3}) in its last row. The velocity fit depends
    on this, so it is kept.
    """
    num_jerks = num_displacements - 2
    banded = np.zeros((num_jerks, num_jerks + 1))
    banded[:, 1:] = np.eye(num_jerks)
    banded[:, :-1] = -np.eye(num_jerks)
    penalty_rows = np.hstack([np.zeros((num_jerks, 1)), banded])  # [M-2, M]
    regulariser = penalty_rows.T @ penalty_rows
    regulariser.setflags(write=False)
    return regulariser


def fit_velocity_profile(poses: np.ndarray, lqr: LQRConfig) -> np.ndarray:
    """Velocity profile [G, M] (m/s) from reference poses [G, M + 1, 3] (§4.2, velocity fit).

    Unknowns z = [v0, a_0 ... a_{M-2}]; displacement i is modelled as
    (v0 dt + dt^2 sum_{k<i} a_k) (cos psi_i, sin psi_i), penalised by `_jerk_regulariser`.
    """
    dt = lqr.discretization_time
    batch, num_poses, _ = poses.shape
    num_displacements = num_poses - 1  # M
    displacements = np.diff(poses[..., :2], axis=1).reshape(batch, -1)  # [G, 2M]: dx0, dy0, dx1, ...

    headings = poses[:, :-1, StateIndex.HEADING]  # [G, M]
    direction = np.empty((batch, 2 * num_displacements))
    direction[:, 0::2] = np.cos(headings)
    direction[:, 1::2] = np.sin(headings)

    design = np.repeat(direction[..., None] * dt**2, num_displacements, axis=2)  # [G, 2M, M]
    design[..., 0] = direction * dt
    above_diagonal = np.repeat(np.triu(np.ones((num_displacements, num_displacements), dtype=bool), k=1), 2, axis=0)
    design[:, above_diagonal] = 0.0

    design_t = design.transpose(0, 2, 1)
    normal = design_t @ design + lqr.jerk_penalty * _jerk_regulariser(num_displacements)
    solution = ((np.linalg.pinv(normal) @ design_t) @ displacements[..., None])[..., 0]  # [G, M]
    return _profile(solution[:, 0], solution[:, 1:], dt)


def fit_curvature_profile(poses: np.ndarray, velocity: np.ndarray, lqr: LQRConfig) -> np.ndarray:
    """Curvature profile [G, M] (1/m) from poses [G, M + 1, 3] and velocity [G, M] (§4.2).

    Unknowns w = [kappa0, kappa_dot_0 ...]; heading change i is modelled as v_i dt kappa_i.
    """
    dt = lqr.discretization_time
    heading_changes = normalize_angle(np.diff(poses[..., StateIndex.HEADING], axis=1))  # [G, M]
    batch, num_displacements = heading_changes.shape

    design = np.repeat(np.tri(num_displacements)[None], batch, axis=0)  # [G, M, M] lower triangle
    design[:, :, 0] = velocity * dt
    design[:, 1:, 1:] *= (velocity * dt**2)[:, 1:, None]

    penalty = lqr.curvature_rate_penalty * np.eye(num_displacements)
    penalty[0, 0] = lqr.initial_curvature_penalty
    design_t = design.transpose(0, 2, 1)
    solution = ((np.linalg.pinv(design_t @ design + penalty) @ design_t) @ heading_changes[..., None])[..., 0]
    return _profile(solution[:, 0], solution[:, 1:], dt)


class BatchLQRTracker:
    """Tracks G reference pose sequences [G, 41, 3]; one `command` call per simulation step."""

    def __init__(self, reference: np.ndarray, lqr: LQRConfig):
        self._lqr = lqr
        self._reference = reference  # [G, 41, 3]
        self._velocity = fit_velocity_profile(reference, lqr)  # [G, 40]
        self._curvature = fit_curvature_profile(reference, self._velocity, lqr)  # [G, 40]
        q_lat = np.asarray(lqr.q_lateral, dtype=np.float64)
        self._q_lateral = q_lat
        horizon = lqr.tracking_horizon
        # Steering entry of the composed input matrix: k dt after k steps.
        self._steps = np.arange(horizon, dtype=np.float64)

    def command(self, step: int, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Acceleration (m/s^2) and steering-rate (rad/s) commands [G] at `step` for states [G, 11]."""
        lqr = self._lqr
        dt, horizon = lqr.discretization_time, lqr.tracking_horizon
        num_profile = self._velocity.shape[1]

        reference_index = min(step + horizon, num_profile - 1)
        reference_velocity = self._velocity[:, reference_index]  # [G]
        window = np.arange(step, step + horizon)
        curvature = self._curvature[:, np.minimum(window, reference_index)]  # [G, N]

        reference_pose = self._reference[:, step]  # [G, 3]
        x_error = state[:, StateIndex.X] - reference_pose[:, 0]
        y_error = state[:, StateIndex.Y] - reference_pose[:, 1]
        reference_heading = reference_pose[:, 2]
        lateral_error = -x_error * np.sin(reference_heading) + y_error * np.cos(reference_heading)
        heading_error = normalize_angle(state[:, StateIndex.HEADING] - reference_heading)
        steering = state[:, StateIndex.STEERING_ANGLE]
        velocity = state[:, StateIndex.VELOCITY_X]

        stopping = (reference_velocity <= lqr.stopping_velocity) & (velocity <= lqr.stopping_velocity)

        # Longitudinal: acceleration held over the horizon, v_N = v_0 + (N dt) a.
        input_gain = horizon * dt
        inverse = -1 / (input_gain * lqr.q_longitudinal * input_gain + lqr.r_longitudinal)
        lqr_accel = inverse * input_gain * lqr.q_longitudinal * (velocity - reference_velocity)
        stop_accel = -lqr.stopping_proportional_gain * (velocity - reference_velocity)
        accel = np.where(stopping, stop_accel, lqr_accel)

        steering_rate = self._lateral_command(lateral_error, heading_error, steering, velocity, lqr_accel, curvature)
        return accel, np.where(stopping, 0.0, steering_rate)

    def _lateral_command(
        self,
        lateral_error: np.ndarray,
        heading_error: np.ndarray,
        steering: np.ndarray,
        velocity: np.ndarray,
        accel: np.ndarray,
        curvature: np.ndarray,
    ) -> np.ndarray:
        """One-step LQR on xi = [lateral error, heading error, steering] over the horizon (§4.3.5).

        Each step k applies Phi_k = I + [[0, v_k dt, 0], [0, 0, v_k dt / L], [0, 0, 0]], input
        [0, 0, dt] and affine term [0, -v_k kappa_k dt, 0]. Steering is unchanged by Phi, so the
        composition reduces to cumulative sums over k (vectorised over batch and horizon).
        """
        lqr = self._lqr
        dt, horizon = lqr.discretization_time, lqr.tracking_horizon
        # Linearisation speeds v_k = v_0 + k dt a (k = 0 ... N-1).
        speeds = _profile(velocity, np.repeat(accel[:, None], horizon, axis=-1), dt)[:, :horizon]  # [G, N]
        lateral_gain = speeds * dt  # Phi[0, 1]
        heading_gain = speeds * dt / lqr.wheel_base  # Phi[1, 2]
        affine = -speeds * curvature * dt  # g[1]

        # Free response (zero input).
        heading_before = heading_error[:, None] + np.pad(
            np.cumsum(heading_gain * steering[:, None] + affine, axis=-1)[:, :-1], [(0, 0), (1, 0)]
        )  # heading error entering step k, [G, N]
        free_lateral = lateral_error + np.sum(lateral_gain * heading_before, axis=-1)
        free_heading = heading_before[:, -1] + heading_gain[:, -1] * steering + affine[:, -1]
        free_steering = normalize_angle(steering)
        free_heading = normalize_angle(free_heading)

        # Input response: steering after k steps is k dt.
        input_heading_before = np.pad(np.cumsum(heading_gain * (self._steps * dt), axis=-1)[:, :-1], [(0, 0), (1, 0)])
        input_lateral = np.sum(lateral_gain * input_heading_before, axis=-1)
        input_heading = input_heading_before[:, -1] + heading_gain[:, -1] * (self._steps[-1] * dt)
        input_steering = horizon * dt

        q = self._q_lateral
        numerator = q[0] * input_lateral * free_lateral + q[1] * input_heading * free_heading + q[2] * input_steering * free_steering
        denominator = q[0] * input_lateral**2 + q[1] * input_heading**2 + q[2] * input_steering**2 + lqr.r_lateral
        return -numerator / denominator
