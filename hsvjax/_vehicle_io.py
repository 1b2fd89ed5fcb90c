"""Vehicle files and presets: TOML/JSON coefficient files to and from a :class:`~hsvjax.Vehicle`
(with provenance tags), the table printed by :func:`describe`, and the presets shipped in
``hsvjax/data``."""

from __future__ import annotations

import functools
import importlib.resources
import json
import pathlib
import tomllib

import jax.numpy as jnp
import numpy as np

from ._vehicle import (
    _EXPECTED,
    _INFO,
    FIELD_NAMES,
    FIELDS,
    Vehicle,
)

__all__ = [
    "VEHICLE_FORMAT_VERSION",
    "vehicle_from_dict",
    "vehicle_to_dict",
    "load_vehicle",
    "save_vehicle",
    "describe",
    "PRESET_NAMES",
    "preset",
]


#: the version :func:`save_vehicle` writes as ``format_version``; files without one (written before
#: it existed, and the shipped presets) are read as version 1
VEHICLE_FORMAT_VERSION = 1


def vehicle_from_dict(data: dict, *, name: str | None = None) -> Vehicle:
    """Build a Vehicle from a mapping of field name to a number/list or to a table
    ``{value = ..., tag = "P|W|A", source = "..."}``.

    The key ``base`` (a preset name) fills in every field the mapping does not give, so a
    user file may override only the numbers it knows. ``format_version`` (written by
    :func:`save_vehicle`) may be absent; a version newer than this hsvjax reads is refused.

    Raises ``ValueError`` naming the field for unknown keys, a ``base`` that is not a preset
    name, a text/bool/null/table where numbers belong, numbers beyond float64's range, a table
    entry with keys other than ``value``, ``tag``, ``source`` and ``unit``, a ``unit`` other
    than the field's, or a ``tag``/``source`` that is not a text; ``TypeError`` when ``data`` is
    not a mapping.
    """
    if not isinstance(data, dict):
        raise TypeError(
            f"vehicle_from_dict: data must be a dict of field name -> value, got "
            f"{type(data).__name__}."
        )
    data = dict(data)
    version = data.pop("format_version", VEHICLE_FORMAT_VERSION)  # files before it: version 1
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(
            f"Vehicle data: format_version must be a positive integer, got {version!r}."
        )
    if version > VEHICLE_FORMAT_VERSION:
        raise ValueError(
            f"Vehicle data has format_version {version}, but this hsvjax reads up to "
            f"{VEHICLE_FORMAT_VERSION}; upgrade hsvjax to read it."
        )
    base_name = data.pop("base", None)
    meta = {k: data.pop(k) for k in ("name", "mode_forces_scale_with_qbar") if k in data}
    entries: dict[str, tuple] = {}
    if base_name is not None and (not isinstance(base_name, str) or base_name not in PRESET_NAMES):
        raise ValueError(
            f"Vehicle data: base must be the name of a preset, one of {PRESET_NAMES}, got "
            f"{base_name!r}."
        )
    if base_name is not None:
        base = preset(base_name)
        for f in FIELDS:
            tag, note = base.tag(f.name)
            entries[f.name] = (np.asarray(getattr(base, f.name)), tag, note)
        meta.setdefault("mode_forces_scale_with_qbar", base.mode_forces_scale_with_qbar)
        meta.setdefault("name", base.name)
    unknown = sorted(set(data) - set(FIELD_NAMES))
    if unknown:
        raise ValueError(
            f"Unknown vehicle field(s) {unknown}. Valid fields: {', '.join(FIELD_NAMES)}."
        )
    for key, item in data.items():
        if isinstance(item, dict):
            if "value" not in item:
                raise ValueError(f"Vehicle field {key!r}: a table entry needs a 'value' key.")
            extra = sorted(set(item) - {"value", "tag", "source", "unit"})
            if extra:
                raise ValueError(
                    f"Vehicle field {key!r}: unknown key(s) {extra} in its table; a table holds "
                    "value, tag, source and unit."
                )
            for k in ("tag", "source", "unit"):
                if k in item and not isinstance(item[k], str):
                    raise ValueError(f"Vehicle field {key!r}: {k} must be a text, got {item[k]!r}.")
            unit = _INFO[key].unit
            if "unit" in item and item["unit"] != unit:
                raise ValueError(
                    f"Vehicle field {key!r} is in {unit}, but its table says unit = "
                    f"{item['unit']!r}; convert the value to {unit} (hsvjax.FIELDS lists the units)."
                )
            entries[key] = (item["value"], item.get("tag", ""), item.get("source", ""))
        else:
            entries[key] = (item, "", "")
    missing = [f for f in FIELD_NAMES if f not in entries]
    if missing:
        raise ValueError(
            f'Vehicle data is missing field(s) {missing}; give them or set base = "parker2007" '
            '(or "three_mode") to take the rest from a preset.'
        )
    kwargs = {}
    for f in FIELDS:
        value = entries[f.name][0]
        if isinstance(value, (bool, str, bytes, type(None))) or (
            isinstance(value, (list, tuple))
            and any(isinstance(x, (bool, str, bytes, type(None), list, tuple, dict)) for x in value)
        ):
            raise ValueError(
                f"Vehicle field {f.name!r}: expected {_EXPECTED[f.kind]} in {f.unit}, "
                f"got {value!r}."
            )
        try:
            arr = np.asarray(value, dtype=np.float64)
        except OverflowError:
            raise ValueError(
                f"Vehicle field {f.name!r}: {value!r} is beyond the range of a float64 number "
                f"(about 1.8e308); give a value in {f.unit}."
            ) from None
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"Vehicle field {f.name!r}: cannot read {value!r} as numbers ({err})."
            ) from None
        if f.kind == "modes":
            arr = np.atleast_1d(arr)
        if arr.ndim != (0 if f.kind == "scalar" else 1):
            raise ValueError(
                f"Vehicle field {f.name!r}: expected {_EXPECTED[f.kind]} in {f.unit}, "
                f"got an array of shape {arr.shape}."
            )
        kwargs[f.name] = jnp.asarray(arr)
    for key, kind in (("name", str), ("mode_forces_scale_with_qbar", bool)):
        if key in meta and not isinstance(meta[key], kind):
            raise ValueError(f"Vehicle data: {key!r} must be a {kind.__name__}, got {meta[key]!r}.")
    provenance = tuple((f.name, entries[f.name][1], entries[f.name][2]) for f in FIELDS)
    return Vehicle(
        **kwargs,
        name=name or meta.get("name", "custom"),
        mode_forces_scale_with_qbar=bool(meta.get("mode_forces_scale_with_qbar", False)),
        provenance=provenance,
    )


def vehicle_to_dict(veh: Vehicle) -> dict:
    """The inverse of :func:`vehicle_from_dict` (values as plain floats/lists, with tags)."""
    out: dict = {
        "format_version": VEHICLE_FORMAT_VERSION,
        "name": veh.name,
        "mode_forces_scale_with_qbar": veh.mode_forces_scale_with_qbar,
    }
    for f in FIELDS:
        v = np.asarray(getattr(veh, f.name))
        if v.ndim > (0 if f.kind == "scalar" else 1):
            raise ValueError(
                "vehicle_to_dict writes one vehicle, not a batch; index the batch first."
            )
        tag, note = veh.tag(f.name)
        entry = {"value": v.tolist(), "unit": f.unit}
        if tag:
            entry["tag"] = tag
        if note:
            entry["source"] = note
        out[f.name] = entry
    return out


def load_vehicle(path, *, name: str | None = None) -> Vehicle:
    """Read a vehicle from a TOML or JSON coefficient file (format of :func:`save_vehicle`)."""
    path = pathlib.Path(path)
    if path.suffix.lower() not in (".toml", ".json"):
        raise ValueError(f"Vehicle file {path} must end in .toml or .json.")
    try:
        text = path.read_text()
        data = (
            tomllib.loads(text)
            if path.suffix.lower() == ".toml"
            else json.loads(text, object_pairs_hook=_no_duplicate_keys)
        )
    except (
        ValueError,
        UnicodeDecodeError,
    ) as err:  # TOMLDecodeError and JSONDecodeError are ValueErrors
        raise ValueError(
            f"Vehicle file {path} is not valid {path.suffix[1:].upper()} ({err}); fix the "
            "file or write it again with hsvjax.save_vehicle."
        ) from None
    if not isinstance(data, dict):
        raise ValueError(  # noqa: TRY004 (bad file content)
            f"Vehicle file {path} must hold a table of fields (field name -> value), got a "
            f"{type(data).__name__}."
        )
    return vehicle_from_dict(data, name=name)


def _no_duplicate_keys(pairs):
    """``json.loads`` hook: a key given twice is refused (JSON would keep the last silently; TOML
    refuses it already)."""
    out = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"the key {k!r} is given twice")
        out[k] = v
    return out


def save_vehicle(veh: Vehicle, path) -> None:
    """Write a vehicle (values, units, provenance tags) as TOML or JSON, by the file's suffix."""
    path = pathlib.Path(path)
    data = vehicle_to_dict(veh)
    if path.suffix.lower() == ".toml":
        import tomli_w

        path.write_text(tomli_w.dumps(data))
    elif path.suffix.lower() == ".json":
        path.write_text(json.dumps(data, indent=2))
    else:
        raise ValueError(f"Vehicle file {path} must end in .toml or .json.")


def describe(veh: Vehicle, *, file=None) -> str:
    """A table of every field: value, unit, provenance tag and source note. Printed and returned."""
    rows = [("field", "value", "unit", "tag", "source")]
    for f in FIELDS:
        v = np.asarray(getattr(veh, f.name))
        if v.ndim == 0:
            text = f"{float(v):.6g}"
        else:
            text = "[" + ", ".join(f"{float(x):.6g}" for x in v.ravel()) + "]"
        tag, note = veh.tag(f.name)
        rows.append((f.name, text, f.unit, tag, note))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = [
        f"Vehicle {veh.name!r} ({veh.n_modes} flexible modes; generalized forces "
        f"{'scale' if veh.mode_forces_scale_with_qbar else 'do not scale'} with qbar)"
    ]
    for r in rows:
        lines.append("  ".join(r[i].ljust(widths[i]) for i in range(4)) + "  " + r[4])
    lines.append(
        "Tags: P published (Parker et al. 2007 / public code), W derived from Wilcox et al. 2010, "
        "A assumed (replace with your vehicle's data)."
    )
    text = "\n".join(lines)
    print(text, file=file)
    return text


PRESET_NAMES = ("parker2007", "three_mode")
"""The vehicle presets shipped in ``hsvjax/data`` (see :mod:`hsvjax.presets`)."""


@functools.cache
def preset(name: str) -> Vehicle:
    """The preset called ``name`` (one of :data:`PRESET_NAMES`), read from its coefficient file."""
    if name not in PRESET_NAMES:
        raise ValueError(f"Unknown vehicle preset {name!r}; choose one of {PRESET_NAMES}.")
    ref = importlib.resources.files("hsvjax") / "data" / f"{name}.toml"
    with importlib.resources.as_file(ref) as path:
        return load_vehicle(path)
