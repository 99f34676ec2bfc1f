"""An independent replay of F1TENTH-Gym's single-track car (gymnasium branch, v1.0), written
from its published equations and integration order, for tests/test_sim.py to hold envs.sim
against. Nothing here calls envs.sim: the model is the gym's closed form (not the force form
envs.sim uses), on numpy arrays, with the gym's order of operations:

per 10 ms physics step
  1. steering delay: the command enters a 2-deep buffer; the car uses the one from two steps
     ago (0 while the buffer fills);
  2. low-level controller on the current state: steering velocity = +-sv_max toward the delayed
     command (0 within 1e-4 rad); acceleration = kp (v_cmd - v), kp by the sign of v and of the
     speed error;
  3. one RK4 step of 10 ms with those raw inputs held; the dynamics function itself applies the
     steering and acceleration constraints, at every stage with that stage's state;
  4. the yaw angle is wrapped into [0, 2 pi); nothing else is clamped.
Kinematic branch whenever v < 0.5 m/s (signed), the gym's centre-of-gravity kinematic model with
yaw rate and slip angle integrated.
"""
import math

import numpy as np

# F1TENTH-Gym's default vehicle parameters (mu is set per run)
PARAMS = dict(C_Sf=4.718, C_Sr=5.4562, lf=0.15875, lr=0.17145, h=0.074, m=3.74, I=0.04712,
              s_min=-0.4189, s_max=0.4189, sv_min=-3.2, sv_max=3.2, v_switch=7.319,
              a_max=9.51, v_min=-5.0, v_max=20.0)
GRAVITY = 9.81
DT = 0.01


def steering_velocity_limit(delta, sv, q):
    at_limit = (delta <= q["s_min"] and sv <= 0) or (delta >= q["s_max"] and sv >= 0)
    return 0.0 if at_limit else float(np.clip(sv, q["sv_min"], q["sv_max"]))


def acceleration_limit(v, a, q):
    if (v <= q["v_min"] and a <= 0) or (v >= q["v_max"] and a >= 0):
        return 0.0
    upper = q["a_max"] * q["v_switch"] / v if v > q["v_switch"] else q["a_max"]
    return float(np.clip(a, -q["a_max"], upper))


def rates(state, u, mu, q=PARAMS):
    """Right-hand side of the ST model with the input constraints applied first."""
    _, _, delta, v, psi, psi_dot, beta = state
    sv = steering_velocity_limit(delta, u[0], q)
    a = acceleration_limit(v, u[1], q)
    lf, lr, h, g = q["lf"], q["lr"], q["h"], GRAVITY
    wb = lf + lr
    if v < 0.5:
        slip = np.arctan(np.tan(delta) * lr / wb)
        slip_rate = sv * (lr / (wb * np.cos(delta) ** 2)) / (1.0 + (np.tan(delta) * lr / wb) ** 2)
        return np.array([
            v * np.cos(psi + slip),
            v * np.sin(psi + slip),
            sv,
            a,
            v * np.cos(slip) * np.tan(delta) / wb,
            (a * np.cos(beta) * np.tan(delta)
             - v * np.sin(beta) * np.tan(delta) * slip_rate
             + v * np.cos(beta) * sv / np.cos(delta) ** 2) / wb,
            slip_rate,
        ])
    front = g * lr - a * h  # load terms of the closed form
    rear = g * lf + a * h
    Cf, Cr, m, I = q["C_Sf"], q["C_Sr"], q["m"], q["I"]
    yaw_acc = (mu * m / (I * wb)) * (
        lf * Cf * front * delta
        + (lr * Cr * rear - lf * Cf * front) * beta
        - (lf * lf * Cf * front + lr * lr * Cr * rear) * psi_dot / v)
    slip_rate = (mu / (v * wb)) * (
        Cf * front * delta
        - (Cr * rear + Cf * front) * beta
        + (Cr * rear * lr - Cf * front * lf) * psi_dot / v) - psi_dot
    return np.array([v * np.cos(psi + beta), v * np.sin(psi + beta), sv, a, psi_dot,
                     yaw_acc, slip_rate])


def runge_kutta(state, u, mu):
    k1 = rates(state, u, mu)
    k2 = rates(state + DT * k1 / 2, u, mu)
    k3 = rates(state + DT * k2 / 2, u, mu)
    k4 = rates(state + DT * k3, u, mu)
    return state + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def controller(v_cmd, steer_cmd, state, q=PARAMS):
    """(raw steering velocity, raw acceleration) toward the commands."""
    err = steer_cmd - state[2]
    sv = math.copysign(q["sv_max"], err) if abs(err) > 1e-4 else 0.0
    dv = v_cmd - state[3]
    if state[3] > 0.0:
        kp = 10.0 * q["a_max"] / (q["v_max"] if dv > 0 else -q["v_min"])
    else:
        kp = 2.0 * q["a_max"] / (q["v_max"] if dv > 0 else -q["v_min"])
    return sv, kp * dv


class GymCar:
    """One car, stepped with (speed, steering) commands like the gym's speed/steering mode."""

    def __init__(self, x, y, yaw, mu):
        self.state = np.array([x, y, 0.0, 0.0, yaw % (2 * math.pi), 0.0, 0.0])
        self.mu = mu
        self.buffer = []  # newest first, at most 2 deep

    def physics_step(self, v_cmd, steer_cmd):
        if len(self.buffer) < 2:
            delayed = 0.0
        else:
            delayed = self.buffer.pop()
        self.buffer.insert(0, steer_cmd)
        u = controller(v_cmd, delayed, self.state)
        self.state = runge_kutta(self.state, u, self.mu)
        self.state[4] %= 2 * math.pi
