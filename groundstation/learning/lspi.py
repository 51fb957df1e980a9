"""Online least-squares policy iteration with epsilon-greedy exploration (Palunko section 6.2,
Algorithm 1), for any environment with a vector state and one scalar action.

The Q-function is linear in its parameters, ``Q(x, u) = phi(x, u)^T theta``, with
``phi(x, u) = state_basis(x) (x) psi(u_bar)``: the product of the caller's state basis functions
and the Chebyshev polynomials of the first kind ``psi_0..psi_degree`` (6.2) of the action scaled
to ``u_bar = -1 + 2 (u - u_low) / (u_high - u_low)`` in [-1, 1]. ``coupling`` (optional) keeps,
for each psi_j, only some state functions: the first ``coupling[j]`` (an int) or those at the
indices ``coupling[j]`` (a sequence). With ``QuadraticBasis`` (``[1, s, s s^T]``) and
``QuadraticBasis.lq_coupling`` the features are exactly those of a linear-quadratic Q-function,
about a third of the full product; ``QuadraticBasis.symmetric_coupling`` keeps of those only
the ones even in (s, u), for problems that look the same mirrored (Q(-s, -u) = Q(s, u)).
For each state Q is a Chebyshev series in the action, so the greedy action is found exactly:
the maximum over the interval is at an end point or at a real root of the derivative inside it.

Learning (Algorithm 1): ``act(x)`` returns, with probability ``epsilon_k`` (``EpsilonDecay``:
``max(floor, initial * decay^k)``), a uniform random action, else the greedy one; and
``observe(x, u, r, x_next)`` accumulates

    Gamma += phi(x, u) phi(x, u)^T
    Lambda += phi(x, u) phi(x_next, h(x_next))^T
    z += phi(x, u) r

from ``Gamma_0 = beta_Gamma I``, ``Lambda_0 = 0``, ``z_0 = beta_Gamma theta_0`` (``theta_0 = 0``,
so ``z_0 = 0``, unless ``initial_theta`` gives a first Q-function and with it h_0). Every
``k_theta`` steps it solves the projected Bellman equation ``Gamma theta = gamma Lambda theta +
z`` (LSTD-Q) and the policy ``h`` becomes greedy in the new ``theta`` (``k_theta = 1`` is fully
optimistic). Palunko prints line 15 of Algorithm 1 without ``gamma``; with it the fixed point
is the discounted Q-function Palunko defines, as in Busoniu et al.'s online LSPI, which
Palunko follows.

Every sample stays in the accumulators scored with the policy of its time, so the learnt Q is
biased by the first, poor policies (the closed-form test shows it). ``forgetting`` < 1 (default
1, Palunko's algorithm) multiplies the accumulators by that factor before each update, so old
samples fade; with it the learner reaches the exact optimum of a linear-quadratic problem.

The learner is pure: no plant, no clock; its random numbers come from its own generator
(``seed``). ``save`` writes it to an ``.npz`` file; ``LSPI.load(path, state_basis)`` restores it
exactly, generator included (the basis is code, so the caller passes it again; its size is
checked).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.polynomial import chebyshev

StateBasis = Callable[[np.ndarray], np.ndarray]

FORMAT = "loadlift-lspi"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class EpsilonDecay:
    """Exploration probability ``epsilon_k = max(floor, initial * decay**k)`` at step k."""

    initial: float = 1.0
    decay: float = 0.995
    floor: float = 0.0

    def __post_init__(self) -> None:
        for name in ("initial", "floor"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"epsilon.{name} must be in [0, 1], got {value!r}")
        if not (math.isfinite(self.decay) and 0.0 < self.decay <= 1.0):
            raise ValueError(f"epsilon.decay must be in (0, 1], got {self.decay!r}")

    def at(self, step: int) -> float:
        return max(self.floor, self.initial * self.decay**step)


class LSPI:
    """Online LSPI with a Chebyshev action basis (see the module docstring).

    ``state_basis(x)`` returns the state basis functions at ``x`` (a 1-D array, the same length
    for every state; include a constant 1 for a bias). ``action_bounds`` = (u_low, u_high).
    ``gamma`` is the discount factor, ``k_theta`` the policy-improvement interval, ``epsilon``
    the exploration schedule (a float is the initial probability with the default decay),
    ``beta`` the small beta_Gamma that keeps Gamma invertible.
    """

    def __init__(
        self,
        state_basis: StateBasis,
        action_bounds: tuple[float, float],
        degree: int = 2,
        gamma: float = 0.95,
        k_theta: int = 7,
        epsilon: EpsilonDecay | float = 1.0,
        beta: float = 1e-3,
        *,
        forgetting: float = 1.0,
        seed: int | None = None,
        n_state_features: int | None = None,
        coupling: tuple[int | tuple[int, ...], ...] | None = None,
        initial_theta: np.ndarray | None = None,
    ) -> None:
        low, high = (float(action_bounds[0]), float(action_bounds[1]))
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ValueError(f"action_bounds must be finite with low < high, got {action_bounds}")
        if not (isinstance(degree, int) and 1 <= degree <= 12):
            raise ValueError(f"degree must be an integer in [1, 12], got {degree!r}")
        if not (math.isfinite(gamma) and 0.0 <= gamma < 1.0):
            raise ValueError(f"gamma must be in [0, 1), got {gamma!r}")
        if not (isinstance(k_theta, int) and k_theta >= 1):
            raise ValueError(f"k_theta must be an integer >= 1, got {k_theta!r}")
        if not (math.isfinite(beta) and beta > 0.0):
            raise ValueError(f"beta must be finite and > 0, got {beta!r}")
        if not (math.isfinite(forgetting) and 0.0 < forgetting <= 1.0):
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}")
        self.state_basis = state_basis
        self.action_bounds = (low, high)
        self.degree = degree
        self.gamma = float(gamma)
        self.k_theta = k_theta
        self.epsilon = epsilon if isinstance(epsilon, EpsilonDecay) else EpsilonDecay(epsilon)
        self.beta = float(beta)
        self.forgetting = float(forgetting)
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        if n_state_features is None:
            n_state_features = getattr(state_basis, "size", None)
        if n_state_features is None or int(n_state_features) < 1:
            raise ValueError(
                "the number of state basis functions is unknown: give the basis a `size` "
                "attribute (as QuadraticBasis has) or pass n_state_features"
            )
        self.n_state_features = int(n_state_features)
        if coupling is None:
            coupling = (self.n_state_features,) * (degree + 1)
        self.coupling, self._selections = _selections(coupling, degree, self.n_state_features)
        sizes = [m if isinstance(m, int) else len(m) for m in self.coupling]
        self._offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        n = self.n_features
        if initial_theta is None:
            self.theta = np.zeros(n)
        else:
            self.theta = np.array(initial_theta, float)
            if self.theta.shape != (n,) or not np.all(np.isfinite(self.theta)):
                raise ValueError(f"initial_theta must be {n} finite values, got {self.theta.shape}")
        # [Gamma | Lambda] side by side: both grow by phi(x, u) times a row, one update.
        self._statistics = np.zeros((n, 2 * n))
        self._statistics[:, :n] = self.beta * np.eye(n)
        self._right = np.zeros(2 * n)  # [phi(x, u), phi(x_next, h(x_next))]
        # z_0 = beta_Gamma theta_0 makes h_0 greedy in theta_0 and the solve a ridge towards it
        # (z_0 = 0 for Palunko's theta_0 = 0), so the first, data-starved improvements stay
        # near h_0 instead of jumping to whatever a handful of samples suggests.
        self.z = self.beta * self.theta
        self.metadata: dict[str, Any] = {}  # what load() read besides the learner
        self.steps = 0  # k
        self.improvements = 0  # l
        self._cached_state: bytes = b""
        self._cached_features = np.zeros(self.n_state_features)

    # -- the Q-function ------------------------------------------------------------------

    @property
    def gamma_matrix(self) -> np.ndarray:
        return self._statistics[:, : self.n_features]

    @gamma_matrix.setter
    def gamma_matrix(self, value: np.ndarray) -> None:
        self._statistics[:, : self.n_features] = value

    @property
    def lambda_matrix(self) -> np.ndarray:
        return self._statistics[:, self.n_features :]

    @lambda_matrix.setter
    def lambda_matrix(self, value: np.ndarray) -> None:
        self._statistics[:, self.n_features :] = value

    @property
    def n_features(self) -> int:
        return int(self._offsets[-1])

    def _state_features(self, x: np.ndarray) -> np.ndarray:
        # act(x_k) and observe(x_k, ...) and the greedy h(x_k) of the step before all need the
        # same state's functions: remember the last.
        x = np.asarray(x, float)
        key = x.tobytes()
        if key == self._cached_state:
            return self._cached_features
        values = np.asarray(self.state_basis(x), float)
        if values.ndim != 1 or len(values) != self.n_state_features:
            raise ValueError(
                f"state_basis must return {self.n_state_features} values, got shape {values.shape}"
            )
        if not math.isfinite(float(values.sum())):
            raise ValueError(f"the state basis is not finite at x = {x}")
        self._cached_state = key
        self._cached_features = values
        return values

    def scaled_action(self, u: float) -> float:
        """u_bar in [-1, 1] of (6.2)."""
        low, high = self.action_bounds
        return -1.0 + 2.0 * (u - low) / (high - low)

    def action_of(self, u_bar: float) -> float:
        low, high = self.action_bounds
        return low + (u_bar + 1.0) * 0.5 * (high - low)

    def chebyshev(self, u_bar: float) -> np.ndarray:
        """psi_0..psi_degree at u_bar by the recurrence (6.2)."""
        psi = np.empty(self.degree + 1)
        psi[0] = 1.0
        psi[1] = u_bar
        for j in range(1, self.degree):
            psi[j + 1] = 2.0 * u_bar * psi[j] - psi[j - 1]
        return psi

    def features(self, x: np.ndarray, u: float, out: np.ndarray | None = None) -> np.ndarray:
        """phi(x, u): for each psi_j, the state functions coupling[j] keeps, times psi_j."""
        state = self._state_features(x)
        psi = self.chebyshev(self.scaled_action(float(u)))
        out = np.empty(self.n_features) if out is None else out
        offsets = self._offsets
        for j, selection in enumerate(self._selections):
            np.multiply(state[selection], psi[j], out=out[offsets[j] : offsets[j + 1]])
        return out

    def q_value(self, x: np.ndarray, u: float) -> float:
        return float(self.features(x, u) @ self.theta)

    def action_coefficients(self, x: np.ndarray) -> np.ndarray:
        """Chebyshev coefficients c_j(x) of Q(x, .) in u_bar: Q = sum_j c_j psi_j(u_bar)."""
        state = self._state_features(x)
        offsets = self._offsets
        return np.array(
            [
                state[selection] @ self.theta[offsets[j] : offsets[j + 1]]
                for j, selection in enumerate(self._selections)
            ]
        )

    def greedy(self, x: np.ndarray) -> float:
        """argmax_u Q(x, u) over [u_low, u_high], exactly (ties: the first candidate, which is
        the interval's midpoint, so the untrained policy holds the middle action)."""
        return self.action_of(_maximize_chebyshev(self.action_coefficients(x)))

    # -- Algorithm 1 ---------------------------------------------------------------------

    def exploration_probability(self) -> float:
        return self.epsilon.at(self.steps)

    def act(self, x: np.ndarray) -> float:
        """Line 9: explore with probability epsilon_k (uniform over the interval), else greedy."""
        if self.rng.random() < self.exploration_probability():
            low, high = self.action_bounds
            return float(self.rng.uniform(low, high))
        return self.greedy(x)

    def observe(
        self, x: np.ndarray, u: float, r: float, x_next: np.ndarray, terminal: bool = False
    ) -> bool:
        """Lines 11-17 for the transition (x, u) -> x_next with reward r. ``terminal``: x_next
        ends an episode (no value follows it). Returns True when the policy was improved."""
        if not (math.isfinite(u) and math.isfinite(r)):
            raise ValueError(f"observe: u and r must be finite, got u={u!r}, r={r!r}")
        low, high = self.action_bounds
        if not low - 1e-9 * (high - low) <= u <= high + 1e-9 * (high - low):
            raise ValueError(f"observe: u={u!r} outside action_bounds [{low}, {high}]")
        n = self.n_features
        right = self._right
        phi = self.features(x, u, right[:n])
        if terminal:
            right[n:] = 0.0
        else:
            self.features(x_next, self.greedy(x_next), right[n:])
        if self.forgetting < 1.0:
            self._statistics *= self.forgetting
            self.z *= self.forgetting
        self._statistics += phi[:, None] * right
        self.z += r * phi
        self.steps += 1
        if self.steps % self.k_theta == 0:
            self.improve()
            return True
        return False

    def improve(self) -> None:
        """Line 15-16: theta from Gamma theta = gamma Lambda theta + z; h greedy in theta."""
        a = self.gamma_matrix - self.gamma * self.lambda_matrix
        try:
            theta: np.ndarray = np.linalg.solve(a, self.z)
        except np.linalg.LinAlgError:
            theta = np.linalg.lstsq(a, self.z, rcond=None)[0]
        if np.all(np.isfinite(theta)):
            self.theta = theta
            self.improvements += 1

    # -- persistence ---------------------------------------------------------------------

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "action_bounds": list(self.action_bounds),
            "degree": self.degree,
            "gamma": self.gamma,
            "k_theta": self.k_theta,
            "epsilon": asdict(self.epsilon),
            "beta": self.beta,
            "forgetting": self.forgetting,
            "seed": self.seed,
            "n_state_features": self.n_state_features,
            "coupling": [m if isinstance(m, int) else list(m) for m in self.coupling],
        }

    def save(self, path: Path | str, metadata: dict[str, Any] | None = None) -> None:
        """Write theta, the accumulators, the counters, the generator and the hyperparameters
        (plus the caller's JSON-able ``metadata``) to ``path`` (.npz)."""
        header = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "hyperparameters": self.hyperparameters(),
            "steps": self.steps,
            "improvements": self.improvements,
            "rng": self.rng.bit_generator.state,
            "metadata": metadata or {},
        }
        with open(path, "wb") as file:
            np.savez(
                file,
                header=np.array(json.dumps(header)),
                theta=self.theta,
                gamma_matrix=self.gamma_matrix,
                lambda_matrix=self.lambda_matrix,
                z=self.z,
            )

    @classmethod
    def load(cls, path: Path | str, state_basis: StateBasis) -> LSPI:
        """The learner ``save`` wrote, with ``state_basis`` (the one it was trained with)."""
        try:
            with np.load(path, allow_pickle=False) as data:
                header = json.loads(str(data["header"]))
                arrays = {k: np.array(data[k], float) for k in ("theta", "gamma_matrix")}
                arrays["lambda_matrix"] = np.array(data["lambda_matrix"], float)
                arrays["z"] = np.array(data["z"], float)
        except (OSError, KeyError, ValueError) as error:
            raise ValueError(f"{path}: not a saved LSPI learner ({error})") from None
        if header.get("format") != FORMAT or header.get("version") != FORMAT_VERSION:
            raise ValueError(
                f"{path}: format {header.get('format')!r} v{header.get('version')!r}, "
                f"expected {FORMAT!r} v{FORMAT_VERSION}"
            )
        h = header["hyperparameters"]
        learner = cls(
            state_basis,
            (h["action_bounds"][0], h["action_bounds"][1]),
            degree=int(h["degree"]),
            gamma=float(h["gamma"]),
            k_theta=int(h["k_theta"]),
            epsilon=EpsilonDecay(**h["epsilon"]),
            beta=float(h["beta"]),
            forgetting=float(h["forgetting"]),
            seed=h["seed"],
            n_state_features=int(h["n_state_features"]),
            coupling=tuple(m if isinstance(m, int) else tuple(m) for m in h["coupling"]),
        )
        n = learner.n_features
        for name, shape in (
            ("theta", (n,)),
            ("gamma_matrix", (n, n)),
            ("lambda_matrix", (n, n)),
            ("z", (n,)),
        ):
            if arrays[name].shape != shape:
                raise ValueError(f"{path}: {name} has shape {arrays[name].shape}, expected {shape}")
            if not np.all(np.isfinite(arrays[name])):
                raise ValueError(f"{path}: {name} is not finite")
            setattr(learner, name, arrays[name])
        learner.steps = int(header["steps"])
        learner.improvements = int(header["improvements"])
        learner.rng.bit_generator.state = header["rng"]
        learner.metadata = dict(header.get("metadata", {}))
        size = getattr(state_basis, "size", None)
        if size is not None and int(size) != learner.n_state_features:
            raise ValueError(
                f"{path}: state_basis has {size} functions, the learner was saved with "
                f"{learner.n_state_features}"
            )
        return learner


class QuadraticBasis:
    """State basis ``[1, s_i, s_i s_j (i <= j)]`` of the scaled state ``s = x / scales``: with
    a quadratic action part (degree 2) it represents the Q-function of any linear-quadratic
    problem exactly. ``scales`` are the state's typical magnitudes, so every function is of
    order one and Gamma stays well conditioned."""

    def __init__(self, scales: tuple[float, ...] | list[float] | np.ndarray) -> None:
        scale = np.asarray(scales, float)
        if scale.ndim != 1 or len(scale) < 1 or not np.all(np.isfinite(scale) & (scale > 0)):
            raise ValueError(f"scales must be a non-empty list of finite values > 0, got {scales}")
        self.inverse_scales = 1.0 / scale
        self.dimension = len(scale)
        self._rows, self._columns = np.triu_indices(self.dimension)
        self.size = 1 + self.dimension + len(self._rows)

    def lq_coupling(self, degree: int) -> tuple[int, ...]:
        """``coupling`` for a linear-quadratic Q-function: psi_0 with every function, psi_1
        with the constant and the linear ones, psi_2 and up with the constant alone."""
        return (self.size, 1 + self.dimension) + (1,) * (degree - 1)

    def symmetric_coupling(self, degree: int) -> tuple[tuple[int, ...], ...]:
        """``lq_coupling`` without the terms odd in (s, u): psi_0 with the constant and the
        products, psi_1 with the linear functions alone, psi_2 and up with the constant. For a
        problem that mirrors onto itself (dynamics and reward unchanged under s -> -s,
        u -> -u) its Q-function has no odd terms, so fitting them only fits noise, and a
        psi_1 constant becomes a push in one direction whatever the state."""
        products = tuple(range(1 + self.dimension, self.size))
        linear = tuple(range(1, 1 + self.dimension))
        return ((0, *products), linear) + ((0,),) * (degree - 1)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        s = np.asarray(x, float) * self.inverse_scales
        out = np.empty(self.size)
        out[0] = 1.0
        out[1 : 1 + self.dimension] = s
        np.multiply(s[self._rows], s[self._columns], out=out[1 + self.dimension :])
        return out


def _selections(
    coupling: Any, degree: int, size: int
) -> tuple[tuple[int | tuple[int, ...], ...], list[slice | np.ndarray]]:
    """Check ``coupling``; return it normalized and, per psi_j, what to take of the state
    functions (a slice for a count: a view, no copy, on the hot path)."""
    if len(coupling) != degree + 1:
        raise ValueError(
            f"coupling must give one entry for each of psi_0..psi_{degree}, got {coupling}"
        )
    normalized: list[int | tuple[int, ...]] = []
    selections: list[slice | np.ndarray] = []
    for entry in coupling:
        if isinstance(entry, int | np.integer) and not isinstance(entry, bool):
            if not 1 <= int(entry) <= size:
                raise ValueError(
                    f"coupling must give, for each of psi_0..psi_{degree}, a count in "
                    f"[1, {size}] or a list of indices, got {coupling}"
                )
            normalized.append(int(entry))
            selections.append(slice(0, int(entry)))
            continue
        indices = tuple(int(i) for i in entry)
        if (
            not indices
            or len(set(indices)) != len(indices)
            or not all(0 <= i < size for i in indices)
        ):
            raise ValueError(
                f"coupling indices must be distinct, in [0, {size}) and not empty, got {entry}"
            )
        normalized.append(indices)
        selections.append(np.array(indices, dtype=int))
    return tuple(normalized), selections


def _maximize_chebyshev(c: np.ndarray) -> float:
    """argmax over [-1, 1] of sum_j c_j T_j(s): end points and the stationary points inside."""
    degree = len(c) - 1
    if degree > 3:
        if not np.any(c[1:]):
            return 0.0
        roots = chebyshev.chebroots(chebyshev.chebder(c))
        inside = [float(r.real) for r in roots if abs(r.imag) < 1e-9 and -1.0 < r.real < 1.0]
        points = np.array([-1.0, 1.0, *inside])
        return float(points[int(np.argmax(chebyshev.chebval(points, c)))])
    # Low degrees (every step of a learner calls this twice): closed forms in plain floats.
    c0, c1 = float(c[0]), float(c[1])
    c2 = float(c[2]) if degree >= 2 else 0.0
    c3 = float(c[3]) if degree >= 3 else 0.0
    if c1 == 0.0 and c2 == 0.0 and c3 == 0.0:
        return 0.0
    candidates = [-1.0, 1.0]
    if degree == 2:
        # c0 + c1 s + c2 (2 s^2 - 1): stationary at s = -c1 / (4 c2).
        if c2 != 0.0:
            candidates.append(-c1 / (4.0 * c2))
    elif degree == 3:
        # d/ds of c0 + c1 s + c2 (2 s^2 - 1) + c3 (4 s^3 - 3 s): 12 c3 s^2 + 4 c2 s + c1 - 3 c3.
        a, b, k = 12.0 * c3, 4.0 * c2, c1 - 3.0 * c3
        if a == 0.0:
            if b != 0.0:
                candidates.append(-k / b)
        else:
            disc = b * b - 4.0 * a * k
            if disc >= 0.0:
                root = math.sqrt(disc)
                candidates += [(-b - root) / (2.0 * a), (-b + root) / (2.0 * a)]
    best_s, best_q = 0.0, -math.inf
    for candidate in candidates:
        u = min(1.0, max(-1.0, candidate))
        q = c0 + c1 * u + c2 * (2.0 * u * u - 1.0) + c3 * (4.0 * u**3 - 3.0 * u)
        if q > best_q:
            best_s, best_q = u, q
    return best_s
