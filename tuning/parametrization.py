"""Log-space parametrisation of any subset of the gains, with bounds, frozen and tied entries.

θ holds one log-gain per free *group*. A group is one entry, or a tied set of
entries (``tie=("axes",)``: the x and y entries of each 4-vector, as in the
paper's gains; ``"joints"``: the two joints' K_v) that keep the ratio they had
at the start: ``gain_i = exp(θ_g) · ratio_i`` with ``ratio_i`` the entry's start
value over the group's geometric mean (1 for the paper's symmetric gains).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import jax
import jax.numpy as jnp
import numpy as np

from fjsac_jax.gains import FEEDFORWARD_FIELDS, Gains, validate_gains
from fjsac_jax.stability import MAX_DT_LAMBDA

#: Fields that can be tuned, in flattening order.
FIELDS = Gains._fields
_SIZES = {name: 2 if name == "k_v" else 4 for name in FIELDS}
#: What ``tie`` can name: the x/y entries of each 4-vector (pairs 0–1 and 2–3), or K_v's two joints.
TIES = ("axes", "joints")


def entry_names() -> list[str]:
    """Names of the 38 flattened entries, e.g. ``gamma_pe[0]``."""
    return [f"{name}[{i}]" for name in FIELDS for i in range(_SIZES[name])]


def flatten_gains(gains: Gains) -> jax.Array:
    """All gain entries as one (38,) vector."""
    return jnp.concatenate([jnp.ravel(jnp.broadcast_to(g, (_SIZES[n],))) for n, g in zip(FIELDS, gains, strict=True)])


def unflatten_gains(flat: jax.Array) -> Gains:
    """Inverse of :func:`flatten_gains`."""
    out, i = [], 0
    for name in FIELDS:
        out.append(flat[i : i + _SIZES[name]])
        i += _SIZES[name]
    return Gains(*out)


@dataclasses.dataclass(frozen=True)
class GainParametrization:
    """θ = log(gain) of each free group; frozen entries keep their base value.

    Attributes:
        base: (38,) starting gains, flattened (NumPy, float64).
        free: (38,) bool, which entries are tuned.
        lower, upper: (38,) bounds in gain units, applied by projection after each step.
        group: (38,) int, the θ index of each free entry (−1 for frozen ones).
        ratio: (38,) each free entry's start value over its group's geometric mean.
    """

    base: np.ndarray
    free: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    group: np.ndarray
    ratio: np.ndarray

    def __hash__(self) -> int:
        return hash(tuple(getattr(self, f.name).tobytes() for f in dataclasses.fields(self)))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, GainParametrization) and hash(self) == hash(other)

    @property
    def size(self) -> int:
        """Length of θ (the number of free groups)."""
        return int(self.group.max()) + 1 if self.free.any() else 0

    @property
    def names(self) -> list[str]:
        """Names of the free groups, in θ order (``gamma_pe[0,1]`` for a tied pair)."""
        names = entry_names()
        out = []
        for g in range(self.size):
            members = [names[i] for i in np.flatnonzero(self.group == g)]
            field = members[0].split("[")[0]
            out.append(members[0] if len(members) == 1 else
                       f"{field}[{','.join(m.split('[')[1][:-1] for m in members)}]")
        return out

    def init(self) -> jax.Array:
        """θ of the base gains."""
        return jnp.asarray(self._group_log(self.base))

    def _group_log(self, flat: np.ndarray) -> np.ndarray:
        """Per group: the log of the geometric mean of ``flat / ratio`` over its entries."""
        idx = np.flatnonzero(self.free)
        logs = np.log(flat[idx] / self.ratio[idx])
        return np.bincount(self.group[idx], logs, self.size) / np.bincount(self.group[idx], None, self.size)

    def to_gains(self, theta: jax.Array) -> Gains:
        """Gains for θ (differentiable)."""
        idx = np.flatnonzero(self.free)
        values = jnp.exp(theta)[self.group[idx]] * self.ratio[idx]
        return unflatten_gains(jnp.asarray(self.base).at[idx].set(values))

    def theta_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of θ: each group's tightest member bound."""
        idx = np.flatnonzero(self.free)
        lo = np.full(self.size, -np.inf)
        hi = np.full(self.size, np.inf)
        np.maximum.at(lo, self.group[idx], np.log(self.lower[idx] / self.ratio[idx]))
        np.minimum.at(hi, self.group[idx], np.log(self.upper[idx] / self.ratio[idx]))
        return lo, hi

    def project(self, theta: jax.Array) -> jax.Array:
        """Clip θ into the log-bounds."""
        lo, hi = self.theta_bounds()
        return jnp.clip(theta, lo, hi)


def make_parametrization(
    base: Gains,
    controller: str,
    *,
    tune: Iterable[str] | None = None,
    freeze: Iterable[str] = (),
    span: float = 20.0,
    bounds: dict[str, tuple[float, float]] | None = None,
    floors: dict[str, float] | None = None,
    tie: Iterable[str] = (),
    motor_inertias: np.ndarray | None = None,
    dt: float = 1e-3,
) -> GainParametrization:
    """Build the tunable set.

    Args:
        base: starting gains (the paper's or a file's).
        controller: ``"DSAC"`` or ``"DMSAC"`` (DMSAC never tunes the feedforward gains).
        tune: field names or entries (``"gamma_pe"``, ``"sigma_x[2]"``) to tune; all by default.
        freeze: fields or entries to keep fixed.
        span: default bounds ``[base / span, base · span]``.
        bounds: explicit ``{field_or_entry: (lower, upper)}`` overrides.
        floors: ``{field_or_entry: value}`` raising the lower bounds to ``value`` (or to the
            start, if that is lower): e.g. the joint-damping floor, :func:`joint_damping_floor`.
        tie: ``"axes"`` ties the x and y entries of every 4-vector (0 with 1, 2 with 3),
            ``"joints"`` the two entries of K_v; a pair is tied only where both are free.
        motor_inertias: (2,) for the K_v stability cap ``K_v ≤ 0.9 · 2 J_m / dt``.
        dt: the simulation step for that cap.

    Raises:
        ValueError: for unknown names, a zero base value on a tuned entry, or bad bounds.

    Example:
        >>> p = make_parametrization(fj.paper_gains(), "DSAC", tie=("axes", "joints"))  # doctest: +SKIP
        >>> p.size  # doctest: +SKIP
        19
    """
    base_flat = np.asarray(flatten_gains(validate_gains(base)), dtype=np.float64)
    free = _select(tune) if tune is not None else np.ones(len(entry_names()), bool)
    free &= ~_select(freeze)
    if controller == "DMSAC":
        free &= ~_select(FEEDFORWARD_FIELDS)
    if np.any(base_flat[free] <= 0):
        bad = [n for n, f, b in zip(entry_names(), free, base_flat, strict=True) if f and b <= 0]
        raise ValueError(f"cannot tune entries whose starting value is 0 in log space: {bad}; freeze them")
    if span <= 1:
        raise ValueError(f"span must be > 1, got {span}")
    lower, upper = _bounds(base_flat, span, bounds or {}, floors or {}, motor_inertias, dt)
    if np.any(base_flat[free] < lower[free]) or np.any(base_flat[free] > upper[free]):
        raise ValueError("starting gains lie outside the bounds")
    group, ratio = _groups(free, base_flat, set(_check_ties(tie)))
    param = GainParametrization(base_flat, free, lower, upper, group, ratio)
    lo, hi = param.theta_bounds()
    if np.any(lo > hi):
        raise ValueError("tied entries have bounds that do not overlap once their start ratio is kept")
    return param


def _select(items: Iterable[str]) -> np.ndarray:
    """The mask of the gain entries ``items`` name (fields or single entries)."""
    names = entry_names()
    index = {n: i for i, n in enumerate(names)}
    mask = np.zeros(len(names), bool)
    for item in items:
        if item in FIELDS:
            mask |= np.array([n.startswith(item + "[") for n in names])
        elif item in index:
            mask[index[item]] = True
        else:
            raise ValueError(f"unknown gain entry {item!r}; use a field of {FIELDS} or e.g. 'gamma_pe[0]'")
    return mask


def _bounds(base_flat: np.ndarray, span: float, bounds: dict, floors: dict, motor_inertias, dt: float):
    """``(lower, upper)`` of every entry: ``base / span … base · span``, K_v's cap, the overrides, the floors."""
    lower, upper = base_flat / span, base_flat * span
    jm = np.asarray(motor_inertias if motor_inertias is not None else [0.1, 0.1], dtype=np.float64)
    kv = _select(["k_v"])
    upper[kv] = np.minimum(upper[kv], 0.9 * MAX_DT_LAMBDA * jm / dt)
    for item, (lo, hi) in bounds.items():
        mask = _select([item])
        if not 0 < lo < hi:
            raise ValueError(f"bounds for {item} must satisfy 0 < lower < upper, got {(lo, hi)}")
        lower[mask], upper[mask] = lo, hi
    for item, value in floors.items():
        mask = _select([item])
        # A floor never cuts off the start (a start below it stays reachable, nothing lower).
        lower[mask] = np.maximum(lower[mask], np.minimum(value, base_flat[mask]))
    return lower, upper


#: Lowest joint-damping rate K_v / J_m [1/s] that ``fjsac-tune`` lets the tuner reach, per controller
#: (the paper's gains have 1200 for DSAC, 350 for DMSAC), see :func:`joint_damping_floor`.
JOINT_DAMPING_RATE = {"DSAC": 150.0, "DMSAC": 80.0}


def joint_damping_floor(motor_inertias: np.ndarray, controller: str = "DSAC",
                        rate: float | None = None) -> np.ndarray:
    """Smallest K_v per joint that keeps the motor-damping rate ``K_v / J_m`` at ``rate`` [1/s].

    Tuning lowers the joint damping K_v, which tracks the train path better, and below a
    controller-specific rate the tuned gains lose stability on paths they were not tuned on.
    Measured on the SPEC arm over 36 held-out paths at 5 stiffness values each
    (``docs/tuner_research.md``): DSAC diverged on 2 of them at 100 1/s and on 4 to 23 at 60,
    on none at 150 (nor on 68 more paths); DMSAC diverged on 8 at 40 1/s and on 16 at 17–35,
    on none at 80. The default ``rate`` is :data:`JOINT_DAMPING_RATE` of the controller.
    """
    rate = JOINT_DAMPING_RATE[controller] if rate is None else rate
    return rate * np.asarray(motor_inertias, float)


def _check_ties(tie: Iterable[str]) -> list[str]:
    tie = [tie] if isinstance(tie, str) else list(tie)
    for item in tie:
        if item not in TIES:
            raise ValueError(f"unknown tie {item!r}; allowed: {TIES}")
    return tie


def _groups(free: np.ndarray, base: np.ndarray, tie: set[str]) -> tuple[np.ndarray, np.ndarray]:
    """θ index of every free entry and its ratio to the group's geometric mean."""
    pairs = []
    start = 0
    for name in FIELDS:
        if name == "k_v" and "joints" in tie:
            pairs.append((start, start + 1))
        elif name != "k_v" and "axes" in tie:
            pairs += [(start, start + 1), (start + 2, start + 3)]
        start += _SIZES[name]
    partner = {}
    for a, b in pairs:
        if free[a] and free[b]:
            partner[b] = a
    group = np.full(free.shape[0], -1, np.int64)
    ratio = np.ones(free.shape[0])
    count = 0
    for i in np.flatnonzero(free):
        if i in partner:
            a = partner[i]
            group[i] = group[a]
            mean = np.sqrt(base[a] * base[i])
            ratio[a], ratio[i] = base[a] / mean, base[i] / mean
        else:
            group[i] = count
            count += 1
    return group, ratio
