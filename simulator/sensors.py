"""Sensor models: the INS (OxTS RT3000 class) and the vehicle's CAN feedback.

INS at 100 Hz: white noise on position, NED velocity, heading, angular rate and
acceleration (RT3000 data-sheet orders of magnitude), quantised to the NCOM
least significant bits (velocity 1e-4 m/s, angles 1e-6 rad, rates 1e-5 rad/s,
accelerations 1e-4 m/s^2), so the lockstep controller sees what the estimator
will decode from real packets. Body velocities, V and beta are derived from
the noisy NED velocity and heading, as the estimator does.

Vehicle feedback: the rear wheel speed is delayed (CAN) and quantised; steering
angle, engine torque and brake torque are reported with their CAN resolution.
Noise comes from one seeded numpy Generator: deterministic for a seed.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from driftgate.bus.messages import InsState, VehicleFeedback
from driftgate.estimator.frames import cg_to_ins
from driftgate.vehicle import two_track as tt

from .scenario import SensorConfig

NCOM_VEL_LSB = 1e-4
NCOM_ANGLE_LSB = 1e-6
NCOM_RATE_LSB = 1e-5
NCOM_ACC_LSB = 1e-4
STEER_LSB = 1e-4  # rad, DRIFT feedback resolution
TORQUE_LSB = 0.5  # Nm
BRAKE_LSB = 1.0  # Nm


def quantise(value: float, lsb: float) -> float:
    return round(value / lsb) * lsb


NOISE_BLOCK = 64  # INS samples drawn per call of the random generator (Sensors.ins_noise)


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class Sensors:
    def __init__(self, cfg: SensorConfig, rng: np.random.Generator, control_dt: float = 0.01):
        self.cfg = cfg
        self.rng = rng
        n = max(int(round(cfg.wheel_speed_delay_s / control_dt)), 0)
        self._omega_hist: deque[float] = deque(maxlen=n + 1)
        self._seq = 0
        self._params_of: SensorConfig | None = None  # the configuration `_params` holds (ins_params)
        self._params = np.zeros(8)
        # the INS draws, NOISE_BLOCK samples at a time: the same stream as one standard_normal(8) per
        # sample (numpy fills an array draw by draw), one generator call in NOISE_BLOCK
        self._noise = np.empty((0, 8))
        self._noise_next = 0

    def reset(self, omega0: float) -> None:
        self._omega_hist.clear()
        for _ in range(self._omega_hist.maxlen or 1):
            self._omega_hist.append(omega0)
        self._seq = 0

    def ins_sample(self, x: np.ndarray, aux: np.ndarray) -> tuple[float, float, float, float, float, float, float, float]:
        """One noisy INS sample as the RT3000 measures it, before its NCOM quantisation (the
        encoder rounds to the LSBs): x, y [m], yaw [rad, wrapped], velocity east, north [m/s], yaw
        rate [rad/s], ax, ay [m/s^2] (body). The same draws as `ins`."""
        return self.ins_sample_from(self.ins_noise(), x, aux)

    def ins_noise(self) -> np.ndarray:
        """The 8 standard-normal draws of one INS sample (velocity east, north, yaw, x, y, yaw rate,
        ax, ay)."""
        i = self._noise_next
        if i == len(self._noise):
            self._noise = self.rng.standard_normal((NOISE_BLOCK, 8))
            i = 0
        self._noise_next = i + 1
        return self._noise[i]

    def ins_params(self) -> np.ndarray:
        """The INS noise and mount as the emulator's kernel takes them (float64: position, velocity,
        yaw, rate, acceleration noise, lever arm x, y, 1.0 when either is non-zero; see
        ncom_emulator.Q_*); the same array while `cfg` stays the same object."""
        c = self.cfg
        if self._params_of is not c:
            lever_on = 1.0 if (c.ins_lever_arm_x_m or c.ins_lever_arm_y_m) else 0.0
            self._params = np.array([c.pos_noise_m, c.vel_noise_mps, c.yaw_noise_rad, c.rate_noise_radps,
                                     c.acc_noise_mps2, c.ins_lever_arm_x_m, c.ins_lever_arm_y_m, lever_on], float)
            self._params_of = c
        return self._params

    def ins_sampled(self) -> None:
        """Count one INS sample taken outside `ins_sample_from` (the emulator's kernel)."""
        self._seq += 1

    def ins_sample_from(self, g: np.ndarray, x: np.ndarray,
                        aux: np.ndarray) -> tuple[float, float, float, float, float, float, float, float]:
        """`ins_sample` with the draws `g` (`ins_noise`) given."""
        c = self.cfg
        # Python floats throughout (numpy scalars give the same IEEE results, at several times the cost)
        g = g.tolist()
        xs = x.tolist()
        psi = xs[tt.S_PSI]
        px, py, vx, vy, r = xs[tt.S_X], xs[tt.S_Y], xs[tt.S_VX], xs[tt.S_VY], xs[tt.S_R]
        ax, ay = float(aux[tt.A_AX]), float(aux[tt.A_AY])
        if c.ins_lever_arm_x_m or c.ins_lever_arm_y_m:  # the INS measures at its mount
            px, py, vx, vy, ax, ay = cg_to_ins(px, py, psi, vx, vy, r, ax, ay, c.ins_lever_arm_x_m,
                                               c.ins_lever_arm_y_m)
        cs, sn = math.cos(psi), math.sin(psi)
        self._seq += 1
        return (px + c.pos_noise_m * g[3], py + c.pos_noise_m * g[4],
                wrap_angle(psi + c.yaw_noise_rad * g[2]),
                vx * cs - vy * sn + c.vel_noise_mps * g[0], vx * sn + vy * cs + c.vel_noise_mps * g[1],
                r + c.rate_noise_radps * g[5], ax + c.acc_noise_mps2 * g[6],
                ay + c.acc_noise_mps2 * g[7])

    def ins(self, t: float, x: np.ndarray, aux: np.ndarray) -> InsState:
        c = self.cfg
        g = self.ins_noise()
        psi = x[tt.S_PSI]
        vx, vy = x[tt.S_VX], x[tt.S_VY]
        # world-frame velocity, as the INS measures it
        ve = vx * math.cos(psi) - vy * math.sin(psi) + c.vel_noise_mps * g[0]
        vn = vx * math.sin(psi) + vy * math.cos(psi) + c.vel_noise_mps * g[1]
        ve = quantise(ve, NCOM_VEL_LSB)
        vn = quantise(vn, NCOM_VEL_LSB)
        psi_m = quantise(wrap_angle(psi + c.yaw_noise_rad * g[2]), NCOM_ANGLE_LSB)
        cp, sp = math.cos(psi_m), math.sin(psi_m)
        vx_m = ve * cp + vn * sp
        vy_m = -ve * sp + vn * cp
        speed = math.hypot(vx_m, vy_m)
        beta = math.atan2(vy_m, vx_m) if speed > 0.5 else 0.0
        self._seq += 1
        return InsState(
            t_ns=int(round(t * 1e9)),
            x_m=x[tt.S_X] + c.pos_noise_m * g[3],
            y_m=x[tt.S_Y] + c.pos_noise_m * g[4],
            psi_rad=psi_m,
            vx_mps=vx_m,
            vy_mps=vy_m,
            yaw_rate_radps=quantise(x[tt.S_R] + c.rate_noise_radps * g[5], NCOM_RATE_LSB),
            ax_mps2=quantise(aux[tt.A_AX] + c.acc_noise_mps2 * g[6], NCOM_ACC_LSB),
            ay_mps2=quantise(aux[tt.A_AY] + c.acc_noise_mps2 * g[7], NCOM_ACC_LSB),
            speed_mps=speed,
            beta_rad=beta,
            nav_status=4,
            valid=True,
            age_s=0.0,
            seq=self._seq,
        )

    def feedback_sample(self, x: np.ndarray) -> tuple[float, float, float, float, float, float]:
        """What the ECU's feedback cycle reports, before the DBC's resolution: steering angle [rad],
        engine torque, brake torque [Nm], rear (delayed), front-left, front-right wheel speeds
        [rad/s]."""
        hist = self._omega_hist
        hist.append(float(x[tt.S_W_R]))
        return (float(x[tt.S_DELTA]), float(x[tt.S_TAU]), float(x[tt.S_TB]), hist[0], float(x[tt.S_W_FL]),
                float(x[tt.S_W_FR]))

    def feedback(self, t: float, x: np.ndarray) -> VehicleFeedback:
        self._omega_hist.append(float(x[tt.S_W_R]))
        w_delayed = self._omega_hist[0]
        lsb = self.cfg.wheel_speed_lsb_radps
        return VehicleFeedback(
            t_ns=int(round(t * 1e9)),
            steer_angle_rad=quantise(float(x[tt.S_DELTA]), STEER_LSB),
            engine_torque_nm=quantise(float(x[tt.S_TAU]), TORQUE_LSB),
            brake_torque_nm=quantise(float(x[tt.S_TB]), BRAKE_LSB),
            wheel_speed_rear_radps=quantise(w_delayed, lsb),
            wheel_speed_fl_radps=quantise(float(x[tt.S_W_FL]), lsb),
            wheel_speed_fr_radps=quantise(float(x[tt.S_W_FR]), lsb),
            drift_mode=1,
            valid=True,
            seq=self._seq,
        )
