"""Uncertain inputs (:class:`Param`, :class:`CorrelatedNormal`, :class:`Derived`), the named
coefficient groups they can move, and the :class:`Model` that lists them."""

from __future__ import annotations

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._vehicle import FIELD_NAMES, FIELDS, Vehicle
from .distributions import Distribution, Normal, Uniform

__all__ = [
    "GROUPS",
    "Input",
    "Param",
    "CorrelatedNormal",
    "Derived",
    "Model",
    "apply_inputs",
    "normal",
    "uniform",
    "scale_model",
]

# ---- named coefficient groups -------------------------------------------------------------------

GROUPS: dict[str, tuple[str, ...]] = {
    "lift": tuple(n for n in FIELD_NAMES if n.startswith("CL_")),
    "drag": tuple(n for n in FIELD_NAMES if n.startswith("CD_")),
    "moment": tuple(n for n in FIELD_NAMES if n.startswith("CM_")),
    "thrust": ("beta",),
    # T = (b1 Phi + b2) a^3 + (b3 Phi + b4) a^2 + (b5 Phi + b6) a + (b7 Phi + b8): 0-based entries
    "thrust_phi": ("beta[0,2,4,6]",),
    "modal_forces": ("N_alpha2", "N_alpha", "N_0", "N_de", "N_dc", "N_Phi"),
    "mode_frequencies": ("omega",),
    "mode_damping": ("zeta",),
    "mass": ("m", "Iyy"),
}
"""Named coefficient groups usable in ``fields``."""

_ENTRY = re.compile(r"^(\w+)\[([^\]]*)\]$")
_KIND = {f.name: f.kind for f in FIELDS}
_BETA_LEN = 8


def _resolve_fields(fields) -> tuple[tuple[str, tuple[int, ...] | None], ...]:
    """Expand groups and parse ``"name[i,j]"`` into ``(name, indices or None)``."""
    if isinstance(fields, str):
        fields = (fields,)
    out = []
    for f in fields:
        if f in GROUPS:
            out.extend(_resolve_fields(GROUPS[f]))
            continue
        if not isinstance(f, str):
            raise TypeError(f"uncertain fields are names (texts), got {f!r}.")
        m = _ENTRY.match(f)
        name, idx = (m.group(1), _indices(f, m.group(2))) if m else (f, None)
        if name not in FIELD_NAMES:
            raise ValueError(
                f"Unknown vehicle field or group {f!r}: use a name of hsvjax.FIELDS "
                f"({', '.join(FIELD_NAMES[:6])}, ...), an entry like 'beta[0,2]', or a group "
                f"of hsvjax.uncertainty.GROUPS ({', '.join(GROUPS)})."
            )
        if idx is not None and _KIND[name] == "scalar":
            raise ValueError(
                f"Uncertain entry {f!r}: {name!r} is one number, not an array; write {name!r}."
            )
        if idx is not None and _KIND[name] == "beta":
            _check_bounds(f, name, idx, _BETA_LEN, "beta has 8 thrust coefficients")
        out.append((name, idx))
    return tuple(out)


def _indices(entry: str, text: str) -> tuple[int, ...]:
    parts = [p.strip() for p in text.split(",")]
    if not parts or not all(p.isdigit() for p in parts):
        raise ValueError(
            f"Uncertain entry {entry!r}: the indices must be integers >= 0 separated by commas, "
            f"as in 'beta[0,2]'."
        )
    return tuple(int(p) for p in parts)


def _check_bounds(entry, name, idx, n, what):
    past = [i for i in idx if i >= n]
    if past:
        raise ValueError(
            f"Uncertain entry {entry!r} is past the end of {name!r}: {what} (entries 0 to "
            f"{n - 1}); index {past[0]} would change nothing."
        )


def _check_against(fields, veh: Vehicle) -> None:
    """ValueError for an entry past the end of the vehicle's array (per-mode fields have one
    entry per flexible mode of *this* vehicle; JAX's scatter would drop it silently)."""
    for name, idx in _resolve_fields(fields):
        if idx is None:
            continue
        n = jnp.shape(getattr(veh, name))[-1]
        what = (
            "beta has 8 thrust coefficients"
            if name == "beta"
            else f"this vehicle ({veh.name}) has {n} flexible mode{'s' if n != 1 else ''}"
        )
        _check_bounds(f"{name}[{','.join(map(str, idx))}]", name, idx, n, what)


def _combine(old, value, how):
    if how == "scale":
        return old * value
    if how == "add":
        return old + value
    return jnp.broadcast_to(value, jnp.shape(old)).astype(jnp.result_type(old))


def _update(veh: Vehicle, name: str, idx, value, how: str) -> Vehicle:
    old = getattr(veh, name)
    if idx is not None:
        _check_against(((f"{name}[{','.join(map(str, idx))}]"),), veh)
    if idx is None:
        new = _combine(old, value, how)
    else:
        ii = jnp.asarray(idx)
        new = old.at[..., ii].set(_combine(old[..., ii], value, how))
    return eqx.tree_at(lambda v: getattr(v, name), veh, new)


class Input(eqx.Module):
    """Base of the entries of a :class:`Model`: ``names`` (its columns), ``sample(key)`` -> values
    ``(len(names),)``, ``nominal()`` -> values, ``apply(veh, values)`` -> vehicle."""

    @property
    def names(self) -> tuple[str, ...]:
        raise NotImplementedError

    def sample(self, key):
        raise NotImplementedError

    def from_unit(self, u):
        """Values ``(len(names),)`` from a point ``u`` of the unit cube (one coordinate per name):
        the inverse-CDF map a quasi-random sampler draws through."""
        raise TypeError(
            f"{type(self).__name__} has no inverse-CDF map (from_unit); sample it with MonteCarlo()."
        )

    def nominal(self):
        raise NotImplementedError

    def apply(self, veh: Vehicle, values, base: Vehicle) -> Vehicle:
        raise NotImplementedError

    def with_sigma(self, sigma) -> Input:
        return self

    def check(self, veh: Vehicle) -> None:
        """``ValueError`` if an entry this input moves is past the end of ``veh``'s array."""

    def describe(self) -> dict:
        raise NotImplementedError


class _OneDraw(Input):
    """An input that is one scalar draw of ``self.dist`` named ``self.name`` (nominal: the
    distribution's centre unless ``self.nominal_value`` is given)."""

    @property
    def names(self):
        return (self.name,)

    def sample(self, key):
        return jnp.reshape(self.dist.sample(key), (1,))

    def from_unit(self, u):
        return jnp.reshape(self.dist.ppf(u[0]), (1,))

    def nominal(self):
        c = self.dist.center if self.nominal_value is None else self.nominal_value
        return jnp.reshape(jnp.asarray(c, dtype=jnp.float64), (1,))


class Param(_OneDraw):
    """One uncertain input put into ``fields`` of the vehicle (``how``: "scale", "set", "add")."""

    name: str = eqx.field(static=True)
    dist: Distribution
    fields: tuple = eqx.field(static=True, default=())
    how: str = eqx.field(static=True, default="scale")
    nominal_value: float | None = eqx.field(static=True, default=None)
    description: str = eqx.field(static=True, default="")

    def __check_init__(self):
        if self.how not in ("scale", "set", "add"):
            raise ValueError(
                f"Param {self.name!r}: how must be 'scale', 'set' or 'add', got {self.how!r}."
            )
        _resolve_fields(self.fields or (self.name,))

    def apply(self, veh, values, base):
        for name, idx in _resolve_fields(self.fields or (self.name,)):
            veh = _update(veh, name, idx, values[0], self.how)
        return veh

    def check(self, veh):
        _check_against(self.fields or (self.name,), veh)

    def with_sigma(self, sigma):
        return eqx.tree_at(lambda p: p.dist, self, self.dist.scaled(sigma))

    def describe(self):
        return {
            "kind": "Param",
            "name": self.name,
            "dist": self.dist.describe(),
            "fields": list(self.fields),
            "how": self.how,
            "nominal": float(self.nominal()[0]),
            "description": self.description,
        }


class CorrelatedNormal(Input):
    """Jointly normal scale factors: factor_j = 1 + sigma_j z_j, z ~ N(0, corr), each put into its
    ``fields[j]`` by multiplication. ``corr`` must be symmetric positive definite."""

    input_names: tuple = eqx.field(static=True)
    fields: tuple = eqx.field(static=True)
    sigma: jax.Array
    corr: jax.Array
    description: str = eqx.field(static=True, default="")

    def __init__(self, names, fields, sigma, corr, description=""):
        self.input_names = tuple(names)
        self.fields = tuple(tuple(f) if not isinstance(f, str) else (f,) for f in fields)
        self.sigma = jnp.asarray(sigma, dtype=jnp.float64)
        self.corr = jnp.asarray(corr, dtype=jnp.float64)
        self.description = description
        k = len(self.input_names)
        if len(self.fields) != k or self.sigma.shape != (k,) or self.corr.shape != (k, k):
            raise ValueError(
                "CorrelatedNormal: names, fields, sigma and corr (k x k) must agree in size."
            )
        c = np.asarray(self.corr)
        if (
            not np.allclose(c, c.T)
            or np.any(np.linalg.eigvalsh(c) <= 0)
            or not np.allclose(np.diag(c), 1)
        ):
            raise ValueError(
                "CorrelatedNormal: corr must be a symmetric positive-definite correlation "
                "matrix with ones on the diagonal."
            )
        for f in self.fields:
            _resolve_fields(f)

    @property
    def names(self):
        return self.input_names

    def sample(self, key):
        L = jnp.linalg.cholesky(self.corr)
        z = jax.random.normal(key, (len(self.input_names),), dtype=jnp.float64)
        return 1.0 + self.sigma * (L @ z)

    def from_unit(self, u):
        L = jnp.linalg.cholesky(self.corr)
        return 1.0 + self.sigma * (L @ jax.scipy.special.ndtri(u))

    def nominal(self):
        return jnp.ones(len(self.input_names), dtype=jnp.float64)

    def check(self, veh):
        for f in self.fields:
            _check_against(f, veh)

    def apply(self, veh, values, base):
        for j, f in enumerate(self.fields):
            for name, idx in _resolve_fields(f):
                veh = _update(veh, name, idx, values[j], "scale")
        return veh

    def with_sigma(self, sigma):
        return eqx.tree_at(lambda p: p.sigma, self, jnp.full_like(self.sigma, sigma))

    def describe(self):
        return {
            "kind": "CorrelatedNormal",
            "names": list(self.input_names),
            "fields": [list(f) for f in self.fields],
            "sigma": np.asarray(self.sigma).tolist(),
            "corr": np.asarray(self.corr).tolist(),
            "description": self.description,
        }


class Derived(_OneDraw):
    """An input whose value is mapped onto the vehicle by ``fn(vehicle, value, base) -> vehicle``
    (``base`` is the unperturbed vehicle the sweep started from). ``fn`` should be a module-level
    function (its qualified name goes into the sweep's manifest; Dask pickles it by reference)."""

    name: str = eqx.field(static=True)
    dist: Distribution
    fn: object = eqx.field(static=True)
    nominal_value: float | None = eqx.field(static=True, default=None)
    description: str = eqx.field(static=True, default="")

    def apply(self, veh, values, base):
        return self.fn(veh, values[0], base)

    def with_sigma(self, sigma):
        return eqx.tree_at(lambda p: p.dist, self, self.dist.scaled(sigma))

    def describe(self):
        fn = (
            getattr(self.fn, "__module__", "?")
            + "."
            + getattr(self.fn, "__qualname__", repr(self.fn))
        )
        return {
            "kind": "Derived",
            "name": self.name,
            "dist": self.dist.describe(),
            "fn": fn,
            "nominal": float(self.nominal()[0]),
            "description": self.description,
        }


class Model(eqx.Module):
    """A list of uncertain inputs (:class:`Param`, :class:`CorrelatedNormal`, :class:`Derived`).

    ``names`` are the parameter columns in order. ``sample(key, i)`` draws sample ``i``
    (values ``(k,)``), ``sample_batch(key, indices)`` many (``(len(indices), k)``);
    ``vehicle(veh, values)`` applies one row to a vehicle; ``nominal()`` the nominal row.
    """

    inputs: tuple
    name: str = eqx.field(static=True, default="custom")

    def __init__(self, inputs, name: str = "custom"):
        self.inputs = tuple(inputs)
        self.name = name
        names = self.names
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"uncertainty.Model: input names must be unique; repeated: {dup}.")
        for p in self.inputs:
            if not isinstance(p, Input):
                raise TypeError(
                    f"uncertainty.Model takes Param/CorrelatedNormal/Derived inputs, got {type(p)}."
                )

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for p in self.inputs for n in p.names)

    def __len__(self):
        return len(self.names)

    def sample(self, key, i):
        """Values of sample ``i``: a function of ``(key, i)`` only."""
        k = jax.random.fold_in(key, i)
        return jnp.concatenate(
            [p.sample(jax.random.fold_in(k, j)) for j, p in enumerate(self.inputs)]
        )

    def sample_batch(self, key, indices, *, n: int | None = None, sampler=None):
        """Rows ``indices`` of the sample table, ``(len(indices), k)`` (compiled). ``sampler``
        (:mod:`hsvjax.uncertainty.samplers`): default :class:`MonteCarlo` (row ``i`` from
        ``(key, i)``); a quasi-random one (``Sobol()``, ``LatinHypercube()``) draws the rows of a
        set of ``n`` (row ``i`` from ``(key, i, n)``), so give ``n``."""
        from .samplers import MonteCarlo

        self.check_sampler(sampler)
        if sampler is None or isinstance(sampler, MonteCarlo):
            return _sample_batch(self, key, jnp.asarray(indices))
        if n is None:
            raise ValueError(
                f"sample_batch: a {type(sampler).__name__} sampler draws the rows of a set of n "
                "points; give n (the size of the whole table)."
            )
        idx = np.asarray(indices)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise ValueError(
                f"sample_batch: rows {idx.min()}..{idx.max()} are not all in 0..{n - 1}."
            )
        u = sampler.unit_points(key, int(n), len(self))[idx]
        return _from_unit(self, jnp.asarray(u))

    def check_sampler(self, sampler) -> None:
        """``TypeError`` for a ``sampler`` this model cannot draw with: not one of
        :mod:`hsvjax.uncertainty.samplers`, or a quasi-random one with an input that has no inverse
        CDF (``None`` is Monte Carlo)."""
        from .samplers import AbstractQuasiRandom, MonteCarlo

        if sampler is None or isinstance(sampler, MonteCarlo):
            return
        if not isinstance(sampler, AbstractQuasiRandom):
            raise TypeError(
                "sampler must be hj.uncertainty.MonteCarlo(), Sobol() or LatinHypercube() (or an "
                f"AbstractQuasiRandom), got {sampler!r}."
            )
        for p in self.inputs:  # an input without an inverse CDF: refused before any work
            p.from_unit(jnp.full(len(p.names), 0.5))

    def nominal(self):
        """The nominal row (every input at its nominal value)."""
        return jnp.concatenate([p.nominal() for p in self.inputs])

    def check(self, veh: Vehicle) -> None:
        """``ValueError`` naming an entry past the end of ``veh``'s array (``"omega[2]"`` on a
        two-mode vehicle: JAX's scatter would drop it, and the input would change nothing).
        Called by :meth:`vehicle`, :meth:`vehicles`, :meth:`sample_vehicles` and :meth:`sampler`."""
        for p in self.inputs:
            p.check(veh)

    def vehicle(self, veh: Vehicle, values) -> Vehicle:
        """``veh`` with one row of values applied (in input order)."""
        self.check(veh)
        return apply_inputs(self.inputs, veh, values)

    def vehicles(self, veh: Vehicle, values) -> Vehicle:
        """A batched vehicle (leading axis) from a table of values ``(n, k)``."""
        self.check(veh)
        values = jnp.asarray(values)
        if values.ndim != 2 or values.shape[1] != len(self):
            raise ValueError(
                f"uncertainty.Model.vehicles: values must be a table (n, {len(self)}) with one "
                f"column per input {list(self.names)}, got shape {values.shape}."
            )
        return _vehicles(self.inputs, veh, values)

    def sample_vehicles(self, veh: Vehicle, key, n: int, *, sampler=None) -> Vehicle:
        """``n`` perturbed copies of ``veh`` (a batched vehicle): rows ``0 … n-1`` of the sample
        table drawn from ``key`` (by ``sampler``, default Monte Carlo; see :meth:`sample_batch`)."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"sample_vehicles: n must be an integer >= 1, got {n!r}.")
        self.check(veh)
        return self.vehicles(veh, self.sample_batch(key, jnp.arange(n), n=n, sampler=sampler))

    def sampler(self, veh: Vehicle):
        """``sampler(key, n)`` -> :meth:`sample_vehicles` (e.g. for a resampling
        :class:`hsvjax.tuning.Ensemble`)."""
        self.check(veh)
        return lambda key, n: self.sample_vehicles(veh, key, n)

    def with_sigma(self, sigma: float, name: str | None = None) -> Model:
        """Every normal input with relative standard deviation ``sigma`` (uniforms unchanged)."""
        return Model(
            [p.with_sigma(sigma) for p in self.inputs], name=name or f"{self.name}@{sigma:g}"
        )

    def describe(self) -> dict:
        return {
            "name": self.name,
            "names": list(self.names),
            "inputs": [p.describe() for p in self.inputs],
        }


@eqx.filter_jit
def _sample_batch(model, key, indices):
    return jax.vmap(lambda i: model.sample(key, i))(indices)


@eqx.filter_jit
def _from_unit(model, u):
    def row(ui):
        out, pos = [], 0
        for p in model.inputs:
            k = len(p.names)
            out.append(p.from_unit(ui[pos : pos + k]))
            pos += k
        return jnp.concatenate(out)

    return jax.vmap(row)(u)


@eqx.filter_jit
def _vehicles(inputs, veh, values):
    return jax.vmap(lambda v: apply_inputs(inputs, veh, v))(values)


def apply_inputs(inputs, veh: Vehicle, values) -> Vehicle:
    """``veh`` with one row of ``values`` put in by ``inputs`` (a Model's ``inputs``), in order."""
    base, pos = veh, 0
    for p in inputs:
        k = len(p.names)
        veh = p.apply(veh, values[pos : pos + k], base)
        pos += k
    return veh


def normal(name, pct, fields=None, *, truncate=4.0, description=""):
    """A scale factor ~ N(1, (pct/100)^2) truncated at ±``truncate`` σ, put into ``fields``
    (default: the field called ``name``)."""
    return Param(
        name,
        Normal(1.0, pct / 100.0, truncate),
        tuple(fields or (name,)),
        "scale",
        None,
        description,
    )


def scale_model(
    fields=("m", "Iyy", "CM_alpha", "CL_alpha", "CL_de", "CD_0"),
    rel: float = 0.05,
    dist: Distribution | str = "uniform",
) -> Model:
    """A simple model: each named field scaled by an independent factor drawn from ``dist``: a
    :class:`Distribution` of the factor (e.g. ``Uniform(0.9, 1.1)``, ``Normal(1.0, 0.05,
    truncate=4)``, ``LogNormal(1.0, 0.05)``; ``rel`` is then not used), or the names
    ``"uniform"`` (``Uniform(1 - rel, 1 + rel)``, the default) and ``"normal"`` (``Normal(1, rel)``
    truncated at ±4σ)."""
    if isinstance(dist, Distribution):
        inputs = [Param(f, dist, (f,), "scale", None, "") for f in fields]
        name = f"scale-{type(dist).__name__.lower()}"
    elif dist == "uniform":
        inputs = [uniform(f, 1.0 - rel, 1.0 + rel, (f,), nominal=1.0) for f in fields]
        name = f"scale-{dist}-{rel:g}"
    elif dist == "normal":
        inputs = [normal(f, 100.0 * rel, (f,)) for f in fields]
        name = f"scale-{dist}-{rel:g}"
    else:
        raise ValueError(
            "scale_model: dist must be a Distribution of the factor (e.g. "
            f"hj.uncertainty.Uniform(0.95, 1.05)) or 'uniform' / 'normal', got {dist!r}."
        )
    return Model(inputs, name=name)


def uniform(name, low, high, fields=None, *, nominal=None, description=""):
    """A scale factor ~ U(low, high) put into ``fields`` (nominal: the midpoint unless given)."""
    return Param(name, Uniform(low, high), tuple(fields or (name,)), "scale", nominal, description)
