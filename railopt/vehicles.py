"""Vehicle models: the 4-axle carriage (paper Eqs 1-8) and the 2-axle half-car.

Both are linear sprung systems ``M ü + C u̇ + K u = S (k_p r + c_p r')`` (gravity
removed: ``u`` is measured from static equilibrium), with ``r`` the displacement of the
wheels (the apparent profile, positive downward) and ``S`` mapping wheel forces onto the
degrees of freedom. Wheels follow the rail, so wheel masses only add to axle loads.

Sign conventions (FORMAT.md): displacements positive downward; pitch positive when the
leading end moves down, so a point a distance ``a`` ahead of a centre moves ``u + a θ``.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

G = 9.81
PROBLEMS = Path(__file__).resolve().parents[1] / "problems"


@dataclass(frozen=True, eq=False)
class LinearVehicle:
    """Matrices of a sprung vehicle and where its sensors and wheels are.

    Attributes
    ----------
    M, C, K : ndarray (n, n)
        Mass (kg, kg m²), damping (N s/m) and stiffness (N/m) matrices.
    S : ndarray (n, n_axles)
        Maps the primary-suspension force of each wheel onto the DOFs.
    k_p, c_p : float
        Primary (wheel) spring N/m and damper N s/m, the same at every wheel.
    acc_dofs, rate_dofs : tuple of int
        DOFs measured as vertical acceleration and as pitch rate, per bogie.
    axle_offsets_m : ndarray (n_axles,)
        Distance of each axle behind axle 1, m.
    gravity : ndarray (n,)
        Weights of the sprung DOFs, N (for static axle loads).
    m_w : float
        Unsprung (wheelset) mass per axle, kg.
    """

    M: np.ndarray
    C: np.ndarray
    K: np.ndarray
    S: np.ndarray
    k_p: float
    c_p: float
    acc_dofs: tuple[int, ...]
    rate_dofs: tuple[int, ...]
    axle_offsets_m: np.ndarray
    gravity: np.ndarray
    m_w: float

    @property
    def n_axles(self) -> int:
        return self.S.shape[1]

    @property
    def channels(self) -> tuple[str, ...]:
        names = []
        for b in range(len(self.acc_dofs)):
            names += [f"bogie{b + 1}_acc", f"bogie{b + 1}_pitch_rate"]
        return tuple(names)

    def natural_frequencies_hz(self) -> np.ndarray:
        """Undamped natural frequencies on fixed wheels, ascending, Hz."""
        from scipy.linalg import eigh

        lam = eigh(self.K, self.M, eigvals_only=True)
        return np.sqrt(np.clip(lam, 0.0, None)) / (2 * np.pi)

    def axle_loads(self) -> np.ndarray:
        """Static load of each axle on the rail, N (the weights W of Section 5)."""
        u = np.linalg.solve(self.K, self.gravity)
        return self.k_p * (self.S.T @ u) + self.m_w * G


@dataclass(frozen=True)
class Carriage:
    """4-axle railway carriage (Figure 1, Table 1/4). SI units.

    ``m_v``/``I_v`` body mass and pitch inertia; ``m_b``/``I_b`` bogie; ``m_w`` wheelset;
    ``k_p``/``c_p`` primary and ``k_s``/``c_s`` secondary suspension (per suspension);
    ``L_b`` bogie centre to axle, ``L_v`` body centre to bogie centre (m).
    """

    m_v: float
    I_v: float
    m_b: float
    I_b: float
    m_w: float
    k_p: float
    c_p: float
    k_s: float
    c_s: float
    L_b: float
    L_v: float

    model = "carriage-4axle"

    def system(self) -> LinearVehicle:
        """Matrices of Eqs 6-8 with DOFs (u_v, u_b1, u_b2, θ_v, θ_b1, θ_b2)."""
        Lv, Lb = self.L_v, self.L_b
        # Each suspension joins a point of one body to a point of another: K = Σ k aᵀa.
        sec = [np.array([-1, 1, 0, -Lv, 0, 0.0]), np.array([-1, 0, 1, Lv, 0, 0.0])]
        Ks = sum(np.outer(a, a) for a in sec)
        S = np.zeros((6, 4))
        S[1, :2] = 1.0
        S[4, :2] = (Lb, -Lb)
        S[2, 2:] = 1.0
        S[5, 2:] = (Lb, -Lb)
        Kp = S @ S.T
        M = np.diag([self.m_v, self.m_b, self.m_b, self.I_v, self.I_b, self.I_b])
        offsets = np.array([0.0, 2 * Lb, 2 * Lv, 2 * Lv + 2 * Lb])
        grav = G * np.array([self.m_v, self.m_b, self.m_b, 0, 0, 0.0])
        return LinearVehicle(
            M=M,
            C=self.c_s * Ks + self.c_p * Kp,
            K=self.k_s * Ks + self.k_p * Kp,
            S=S,
            k_p=self.k_p,
            c_p=self.c_p,
            acc_dofs=(1, 2),
            rate_dofs=(4, 5),
            axle_offsets_m=offsets,
            gravity=grav,
            m_w=self.m_w,
        )


@dataclass(frozen=True)
class HalfCar:
    """2-axle half-car (Figure 6, Tables 2 and 6): one rigid body on two axles.

    ``m_s``/``I_s`` body mass (kg) and pitch inertia (kg m²); ``K``/``C`` spring (N/m)
    and damper (N s/m) per axle; ``D`` centre of mass to each axle (m); ``m_w`` an
    optional unsprung mass per axle (kg) that only adds to the axle loads;
    ``axle_load_N``, when given, overrides the static axle load (a half-car standing
    for one bogie of a carriage carries a share of the body, Section 6.2).
    """

    m_s: float
    I_s: float
    K: float
    C: float
    D: float
    m_w: float = 0.0
    axle_load_N: float | None = None

    model = "halfcar-2axle"

    def system(self) -> LinearVehicle:
        """Matrices with DOFs (u_s, θ_s)."""
        S = np.array([[1.0, 1.0], [self.D, -self.D]])
        Kp = S @ S.T
        grav = G * np.array([self.m_s, 0.0])
        if self.axle_load_N is not None:
            # Scale gravity so that axle_loads() gives the stated load.
            grav = np.array([2 * (self.axle_load_N - self.m_w * G), 0.0])
        return LinearVehicle(
            M=np.diag([self.m_s, self.I_s]),
            C=self.C * Kp,
            K=self.K * Kp,
            S=S,
            k_p=self.K,
            c_p=self.C,
            acc_dofs=(0,),
            rate_dofs=(1,),
            axle_offsets_m=np.array([0.0, 2 * self.D]),
            gravity=grav,
            m_w=self.m_w,
        )


Vehicle = Carriage | HalfCar
LOCAL = {"carriage-4axle": ("m_v", "I_v"), "halfcar-2axle": ("m_s", "I_s")}


def make_vehicle(model: str, props: dict) -> Vehicle:
    """Build a vehicle from a flat dict of properties (extra keys are ignored)."""
    cls = {"carriage-4axle": Carriage, "halfcar-2axle": HalfCar}[model]
    names = {f.name for f in fields(cls)}
    return cls(**{k: float(v) for k, v in props.items() if k in names})


def halfcar_for_bogie(carriage: Carriage) -> HalfCar:
    """The half-car of Table 6 standing for one bogie of a carriage.

    Its axle load is the carriage's (body share included), as in Section 6.2.
    """
    W = float(carriage.system().axle_loads()[0])
    return HalfCar(
        m_s=carriage.m_b,
        I_s=carriage.I_b,
        K=carriage.k_p,
        C=carriage.c_p,
        D=carriage.L_b,
        m_w=carriage.m_w,
        axle_load_N=W,
    )


def with_local(vehicle: Vehicle, **local: float) -> Vehicle:
    """Copy of ``vehicle`` with some properties replaced."""
    return replace(vehicle, **local)


def parameter_sets(path: Path | None = None) -> dict[str, Vehicle]:
    """The paper's vehicle tables (1, 2, 4, 6) from ``problems/vehicles.toml``."""
    with open(path or PROBLEMS / "vehicles.toml", "rb") as f:
        data = tomllib.load(f)
    out = {}
    for name, table in data.items():
        table = dict(table)
        model = table.pop("model")
        out[name] = make_vehicle(model, table)
    return out
