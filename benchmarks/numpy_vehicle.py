"""The closed-loop KEEP step (LQR lane keeping + IDM speed, bicycle-plus-roll model, RK4) in vectorised NumPy.

A line-for-line port of ``dynamics`` (linear tyre), used as the NumPy baseline of ``bench_dynamics.py``.
It implements the same arithmetic, including the once-per-step heading trigonometry, so that the two
runs compare implementations of one algorithm.
"""

from __future__ import annotations

import numpy as np

G = 9.81


class NumpyKeepLoop:
    """Batched closed loop for ``N`` cars in their lane, all arrays ``[N]`` or ``[N, 8]``."""

    def __init__(self, vehicle, controls, lane_y: float, dt: float, dtype=np.float32):
        self.p = {k: dtype(v) for k, v in vehicle._asdict().items()}
        self.speeds = np.asarray(controls.gains.speeds, dtype=dtype)
        self.gains = np.asarray(controls.gains.gains, dtype=dtype)
        self.idm = {k: dtype(v) for k, v in controls.idm._asdict().items()}
        self.desired_speed = dtype(controls.desired_speed)
        self.lane_y = dtype(lane_y)
        self.dt = dtype(dt)
        self.dtype = dtype
        p = self.p
        p["L"] = p["cg_to_front_axle"] + p["cg_to_rear_axle"]
        p["ix"] = p["roll_inertia"] + p["sprung_mass"] * p["roll_arm"] ** 2
        p["K_us"] = (
            p["mass"]
            / p["L"]
            * (
                p["cg_to_rear_axle"] / p["cornering_stiffness_front"]
                - p["cg_to_front_axle"] / p["cornering_stiffness_rear"]
            )
        )
        msh = p["sprung_mass"] * p["roll_arm"]
        p["roll_gradient"] = msh / (p["roll_stiffness"] - msh * G)

    def control(self, x):
        p, vx = self.p, x[:, 3]
        idx = np.clip(np.searchsorted(self.speeds, vx) - 1, 0, len(self.speeds) - 2)
        lo, hi = self.speeds[idx], self.speeds[idx + 1]
        frac = np.clip((vx - lo) / (hi - lo), 0, 1)[:, None]
        k = self.gains[idx] * (1 - frac) + self.gains[idx + 1] * frac
        err = np.stack([x[:, 1] - self.lane_y, x[:, 2], x[:, 4], x[:, 5], x[:, 6], x[:, 7]], axis=1)
        steer = -np.sum(k * err, axis=1)
        q = self.idm
        v = np.maximum(vx, 0)
        free = np.maximum(v / self.desired_speed, 1e-6) ** q["exponent"]
        accel = q["max_accel"] * (1 - free)
        del p
        return steer, accel

    def derivative(self, x, delta, accel, psi0, c0, s0):
        p = self.p
        psi, vx, vy, r, phi, pr = x[:, 2], x[:, 3], x[:, 4], x[:, 5], x[:, 6], x[:, 7]
        eps = psi - psi0
        e2 = eps * eps
        ce = 1 - e2 * (0.5 - e2 / 24)
        se = eps * (1 - e2 * (1 / 6 - e2 / 120))
        cos_psi, sin_psi = c0 * ce - s0 * se, s0 * ce + c0 * se
        m, ms, h = p["mass"], p["sprung_mass"], p["roll_arm"]
        lf, lr, L = p["cg_to_front_axle"], p["cg_to_rear_axle"], p["L"]
        iz, ixz, ix = p["yaw_inertia"], p["roll_yaw_inertia"], p["ix"]
        load_f = np.maximum(m * (G * lr - accel * p["cg_height"]) / L, 0)
        load_r = np.maximum(m * (G * lf + accel * p["cg_height"]) / L, 0)
        cf = p["cornering_stiffness_front"] * load_f / (m * G * lr / L)
        cr = p["cornering_stiffness_rear"] * load_r / (m * G * lf / L)
        vxs = np.maximum(vx, max(p["kinematic_below"], 0.1))
        ff = cf * (delta - (vy + lf * r) / vxs)
        fr = cr * (-(vy - lr * r) / vxs)
        roll_m = (ms * G * h - p["roll_stiffness"]) * phi - p["roll_damping"] * pr
        msh = ms * h
        det = m * (iz * ix - ixz**2) - msh**2 * iz
        force, yaw_m = ff + fr, lf * ff - lr * fr
        lat_dyn = ((iz * ix - ixz**2) * force + msh * ixz * yaw_m + msh * iz * roll_m) / det
        yaw_dyn = (msh * ixz * force + (m * ix - msh**2) * yaw_m + m * ixz * roll_m) / det
        tan_d = np.tan(delta)
        r_kin = vx * tan_d / L
        yaw_kin = (r_kin - r) / 0.1 + accel * tan_d / L
        vy_kin = (lr * r_kin - vy) / 0.1 + lr * accel * tan_d / L
        lat_kin = vy_kin + vx * r
        w = np.clip((vx - p["kinematic_below"]) / (p["dynamic_above"] - p["kinematic_below"]), 0, 1)
        w = w * w * (3 - 2 * w)
        lat = w * lat_dyn + (1 - w) * lat_kin
        yaw = w * yaw_dyn + (1 - w) * yaw_kin
        roll_acc = (roll_m + ixz * yaw + msh * lat) / ix
        return np.stack(
            [
                vx * cos_psi - vy * sin_psi,
                vx * sin_psi + vy * cos_psi,
                r,
                accel + vy * r,
                lat - vx * r,
                yaw,
                pr,
                roll_acc,
            ],
            axis=1,
        )

    def limit(self, steer, accel, vx):
        p = self.p
        steer = np.clip(steer, -p["max_steer"], p["max_steer"])
        upper = p["max_accel"] * p["switch_speed"] / np.maximum(vx, p["switch_speed"])
        upper = np.where(vx >= p["max_speed"], 0, upper)
        accel = np.clip(accel, -p["max_accel"], upper)
        fade = np.clip(vx / 0.5, 0, 1)
        return steer, np.where(accel < 0, accel * fade, accel)

    def step(self, x):
        steer, accel = self.control(x)
        psi0 = x[:, 2]
        c0, s0 = np.cos(psi0), np.sin(psi0)
        dt = self.dt

        def f(z):
            d, a = self.limit(steer, accel, z[:, 3])
            return self.derivative(z, d, a, psi0, c0, s0)

        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        return x + (dt / 6) * (k1 + 2 * k2 + 2 * k3 + k4)

    def rollout(self, x, n_steps):
        for _ in range(n_steps):
            x = self.step(x)
        return x
