"""The on-disk format of a sweep folder: manifest (fingerprints of the inputs, the code and the
versions), atomic chunk files that carry the sweep's fingerprint, the folder lock, damaged and
foreign file handling, and :class:`SweepResult` / :func:`load_sweep` to read it.

Everything read from the folder is distrusted: files are opened only when they are regular files
(never through a symbolic link, never blocking on a FIFO), counts in the manifest are checked and
bounded by the files present, parse errors become a ``ValueError`` naming the file, temporary
files are created by :mod:`tempfile` (``O_EXCL``, unpredictable names) in the folder, and the lock
is an ``fcntl.flock`` on ``.lock`` (one holder, whatever the race)."""

from __future__ import annotations

import dataclasses
import errno
import functools
import hashlib
import io
import json
import os
import pathlib
import platform
import re
import socket
import stat
import tempfile
import time
import types
import warnings
import zipfile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import atmosphere
from ._simulate import SimResult

try:
    import fcntl
except ImportError:  # not POSIX (Windows): msvcrt's byte-range lock below
    fcntl = None  # type: ignore[assignment]

FORMAT = "hsvjax-sweep/2"
RESULT_NAMES = tuple(SimResult._name_to_item)

# The variables a sweep saves (final values, and trajectories on request): name -> (function of a
# Simulation, unit).
_VARS = {
    "gamma": (lambda r: jnp.degrees(r.gamma), "deg"),
    "mach": (lambda r: atmosphere.mach(r.x.h, r.x.V), "-"),
    "V": (lambda r: r.x.V, "ft/s"),
    "h": (lambda r: r.x.h, "ft"),
    "alpha": (lambda r: jnp.degrees(r.x.alpha), "deg"),
    "theta": (lambda r: jnp.degrees(r.x.theta), "deg"),
    "Q": (lambda r: jnp.degrees(r.x.Q), "deg/s"),
    "delta_e": (lambda r: jnp.degrees(r.u.delta_e), "deg"),
    "Phi": (lambda r: r.u.Phi, "-"),
    "eta1": (lambda r: r.x.eta[..., 0], "-"),
}
VARIABLES = tuple(_VARS)
DEFAULT_TRAJECTORIES = ("gamma", "mach", "alpha", "delta_e", "Phi")

# ---- manifest -----------------------------------------------------------------------------------


def _fingerprint(tree) -> str:
    """sha256 of a pytree's structure and every array leaf (dtype, shape, bytes)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    h = hashlib.sha256(re.sub(r" at 0x[0-9a-f]+", "", str(treedef)).encode())
    for x in leaves:
        if eqx.is_array(x) or isinstance(x, (int, float, bool, np.number)):
            a = np.asarray(x)
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(np.ascontiguousarray(a).tobytes())
        else:
            h.update(re.sub(r" at 0x[0-9a-f]+", "", repr(x)).encode())
    return h.hexdigest()[:16]


def _classes(tree, seen=None) -> set:
    """The classes of every Module / dataclass node of a pytree (nested controllers, gains)."""
    seen = set() if seen is None else seen
    if isinstance(tree, (list, tuple)):
        for x in tree:
            _classes(x, seen)
    elif isinstance(tree, dict):
        for x in tree.values():
            _classes(x, seen)
    elif dataclasses.is_dataclass(tree) and not isinstance(tree, type):
        if type(tree) not in seen:
            seen.add(type(tree))
        for f in dataclasses.fields(tree):
            _classes(getattr(tree, f.name, None), seen)
    return seen


def _const_repr(c) -> str:
    """repr of a code constant, the same in every process (sets: sorted, whatever the hash seed)."""
    if isinstance(c, frozenset):
        return "frozenset({" + ", ".join(sorted(_const_repr(x) for x in c)) + "})"
    if isinstance(c, tuple):
        return "(" + ", ".join(_const_repr(x) for x in c) + ",)"
    return repr(c)


def _code_text(code, out: list, funcs_seen: set, globals_: dict, module: str):
    """The bytecode, names and constants of a code object (nested ones too), and those of the
    module-level functions of the same module it calls (helpers edited with the class count)."""
    out.append(code.co_code.hex())
    out.append(repr((code.co_names, code.co_varnames, code.co_freevars)))
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            _code_text(c, out, funcs_seen, globals_, module)
        else:
            out.append(_const_repr(c))
    for name in code.co_names:
        g = globals_.get(name)
        if isinstance(g, types.FunctionType) and g.__module__ == module and id(g) not in funcs_seen:
            funcs_seen.add(id(g))
            out.append(f"def {name}")
            _code_text(g.__code__, out, funcs_seen, g.__globals__, module)


def _class_code(cls) -> str:
    """What a class computes with: the bytecode of its methods and properties (and of the
    module-level helpers they call), its plain class attributes, for it and its bases outside
    equinox/JAX/builtins. Bytecode, not source: a class redefined in a notebook or REPL under the
    same name is told apart, whatever file its module name points to."""
    out: list = []
    seen: set = set()
    for c in cls.__mro__:
        mod = getattr(c, "__module__", "") or ""
        if mod.split(".")[0] in ("builtins", "equinox", "jax", "abc", "typing"):
            continue
        out.append(f"class {mod}.{c.__qualname__}")
        for name, v in sorted(vars(c).items()):
            if isinstance(v, (staticmethod, classmethod)):
                v = v.__func__
            fns = [v.fget, v.fset, v.fdel] if isinstance(v, property) else [v]
            for f in fns:
                code = getattr(f, "__code__", None)
                if isinstance(code, types.CodeType):
                    out.append(f"{name}:")
                    _code_text(code, out, seen, getattr(f, "__globals__", {}), mod)
            if isinstance(v, (int, float, str, bool, tuple)) and not name.startswith("__"):
                out.append(f"{name}={v!r}")
    return "\n".join(out)


def _controller_fingerprint(ctrl) -> dict:
    """The controller's identity: its arrays, its static structure (classes, static fields,
    layout) and the code of its classes, hashed separately so that a refusal can say which."""
    leaves, treedef = jax.tree_util.tree_flatten(ctrl)
    arrays = hashlib.sha256()
    others = []  # leaves that are not numbers (functions, objects) belong to the structure
    for x in leaves:
        if eqx.is_array(x) or isinstance(x, (int, float, bool, complex, np.number)):
            a = np.asarray(x)
            arrays.update(f"{a.dtype}{a.shape}".encode())
            arrays.update(np.ascontiguousarray(a).tobytes())
        else:
            others.append(re.sub(r" at 0x[0-9a-f]+", "", repr(x)))
    structure = re.sub(r" at 0x[0-9a-f]+", "", str(treedef)) + "\n".join(others)
    code = "\n".join(sorted(_class_code(c) for c in _classes(ctrl)))
    return {
        "type": type(ctrl).__name__,
        "variant": str(getattr(ctrl, "variant", "")),
        "arrays": arrays.hexdigest()[:16],
        "structure": hashlib.sha256(structure.encode()).hexdigest()[:16],
        "code": hashlib.sha256(code.encode()).hexdigest()[:16],
    }


# hsvjax modules whose code does not change what a sweep computes (reading, plotting, tuning)
_NOT_IN_CODE_FINGERPRINT = (
    "_sweep_store.py",
    "stats.py",
    "plotting",
    "tuning",
    "studies",
    "__main__.py",  # the command line's entry (python -m hsvjax)
)


@functools.lru_cache(maxsize=1)
def _package_code_fingerprint() -> str:
    """sha256 of hsvjax's own Python sources (those that enter a run), read once per process."""
    root = pathlib.Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        rel = f.relative_to(root)
        if rel.parts[0] in _NOT_IN_CODE_FINGERPRINT:
            continue
        h.update(str(rel).encode() + b"\0")
        try:
            h.update(f.read_bytes())
        except OSError:
            h.update(b"<unreadable>")
    return h.hexdigest()[:16]


def _versions() -> dict:
    import importlib.metadata

    import diffrax

    try:
        hsvjax_version = importlib.metadata.version("hsvjax")
    except importlib.metadata.PackageNotFoundError:  # run from a source tree, not installed
        hsvjax_version = "unknown"
    return {
        "hsvjax": hsvjax_version,
        "jax": jax.__version__,
        "diffrax": diffrax.__version__,
        # the controller's code is fingerprinted by its bytecode, which each Python version changes
        "python": platform.python_version(),
    }


# the manifest entries that make up a sweep's identity (its fingerprint); the others (format,
# units, result codes) describe how to read the files
IDENTITY = (
    "n",
    "chunk_size",
    "key_data",
    "key_impl",
    "scenario",
    "controller",
    "vehicle",
    "model",
    "param_names",
    "options",
    "trajectories",
    "code",
    "versions",
)


def _identity(manifest) -> dict:
    ident = {k: manifest.get(k) for k in IDENTITY}
    if "sampler" in manifest:  # a quasi-random table (Monte Carlo sweeps record none)
        ident["sampler"] = manifest["sampler"]
    return ident


def _sweep_fingerprint(identity) -> str:
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:32]


def _key_data(key):
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        impl = str(jax.random.key_impl(key))
        return np.asarray(jax.random.key_data(key)), impl
    return np.asarray(key, dtype=np.uint32), "raw uint32 key data"


def _manifest(
    veh, ctrl, scenario, model, key_data, key_impl, n, chunk_size, opts, traj, sampler=None
):
    m = {
        "format": FORMAT,
        "n": int(n),
        "chunk_size": int(chunk_size),
        "n_chunks": int(-(-n // chunk_size)),
        "key_data": key_data.tolist(),
        "key_impl": key_impl,
        "scenario": {
            "name": scenario.name,
            "duration": scenario.duration,
            "n_save": scenario.n_save,
            "fingerprint": _fingerprint(scenario),
        },
        "controller": _controller_fingerprint(ctrl),
        "vehicle": {"name": veh.name, "fingerprint": _fingerprint(veh)},
        "model": dict(model.describe(), fingerprint=_fingerprint(model)),
        "param_names": list(model.names),
        "options": {
            k: (v if isinstance(v, (int, float, str, bool)) else repr(v)) for k, v in opts.items()
        },
        "trajectories": list(traj),
        "code": {"hsvjax": _package_code_fingerprint()},
        "versions": _versions(),
        "units": {k: u for k, (_, u) in _VARS.items()} | {"t_end": "s"},
        "result_codes": list(RESULT_NAMES),
    }
    from .uncertainty.samplers import MonteCarlo

    if sampler is not None and not isinstance(sampler, MonteCarlo):
        m["sampler"] = sampler.describe()
    m["fingerprint"] = _sweep_fingerprint(_identity(m))
    return m


def _diff(old, new, prefix=""):
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, "<missing>"), new.get(k, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += _diff(a, b, prefix + k + ".")
        elif a != b:
            out.append(f"{prefix}{k}: {str(a)[:60]} (on disk) vs {str(b)[:60]} (now)")
    return out


# ---- distrustful file access ----------------------------------------------------------------------

_MAX_MANIFEST_BYTES = 16 << 20  # a manifest is a few kB; refuse to read a huge one
_MAX_LOCK_BYTES = 4096
_MAX_SAMPLES_PER_RUN = 10**7  # n_save (time points per run) read from a manifest
_CHUNK_NAME = re.compile(r"chunk_(\d{5,9})\.npz")


class _NotRegular(ValueError):
    """A path in a sweep folder that is not a regular file (FIFO, device, folder, symlink)."""


def _kind(mode) -> str:
    for test, name in (
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISLNK, "a symbolic link"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def _open_regular(path: pathlib.Path, flags=os.O_RDONLY, mode=0o644) -> int:
    """``os.open`` that never follows a symbolic link nor blocks on a FIFO, and returns a
    descriptor only for a regular file (``_NotRegular`` otherwise; FileNotFoundError as usual)."""
    try:  # look before opening: opening a device or a FIFO can have effects of its own
        before = os.lstat(path).st_mode
    except FileNotFoundError:
        if not flags & os.O_CREAT:
            raise
    else:
        if not stat.S_ISREG(before):
            raise _NotRegular(f"{path} is {_kind(before)}")
    try:
        fd = os.open(
            path,
            flags
            | getattr(os, "O_NOFOLLOW", 0)
            | getattr(os, "O_NONBLOCK", 0)
            | getattr(os, "O_CLOEXEC", 0)
            | getattr(os, "O_BINARY", 0),
            mode,
        )
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise _NotRegular(f"{path} is a symbolic link") from None
        if err.errno in (errno.ENXIO, errno.EISDIR, errno.ENODEV):
            raise _NotRegular(f"{path} is {_kind(os.lstat(path).st_mode)}") from None
        raise
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise _NotRegular(f"{path} is {_kind(st.st_mode)}")
    return fd


def _read_regular(path: pathlib.Path, limit: int | None = None) -> bytes:
    """The bytes of a regular file (at most ``limit``: ``ValueError`` beyond)."""
    fd = _open_regular(path)
    with os.fdopen(fd, "rb") as f:
        data = f.read() if limit is None else f.read(limit + 1)
    if limit is not None and len(data) > limit:
        raise ValueError(f"{path} is larger than {limit} bytes")
    return data


def _write_atomic(path: pathlib.Path, writer):
    """Write ``path`` through a temporary file that :mod:`tempfile` creates in the same folder
    (``O_EXCL``, an unpredictable name: a link planted in advance is never written through), then
    rename it over ``path`` (a rename replaces a link there, never its target)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            writer(f)
            f.flush()
            if hasattr(os, "fchmod"):  # mkstemp makes it 0600
                os.fchmod(f.fileno(), 0o644)
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with _suppress_oserror():
            os.unlink(tmp)
        raise


class _suppress_oserror:
    def __enter__(self):
        return self

    def __exit__(self, kind, err, tb):
        return kind is not None and issubclass(kind, OSError)


def _leftover_temporaries(path: pathlib.Path):
    """Temporary files of killed writes (``.<name>.<random>.tmp``, and ``.<name>.tmp-<pid>`` of
    earlier versions); the lock keeps live writers out while they are removed."""
    for entry in os.scandir(path):
        name = entry.name
        if name.startswith(".") and (name.endswith(".tmp") or ".tmp-" in name):
            yield pathlib.Path(entry.path)


def _chunk_path(path, c):
    return path / f"chunk_{c:05d}.npz"


def _present_chunks(path: pathlib.Path, n_chunks: int) -> dict:
    """``{chunk number: path}`` of the chunk files in the folder (a listing: whatever
    ``n_chunks`` says, the work is bounded by the files present)."""
    found = {}
    try:
        entries = list(os.scandir(path))
    except OSError:
        return found
    for entry in entries:
        m = _CHUNK_NAME.fullmatch(entry.name)
        if m and int(m.group(1)) < n_chunks and entry.name == f"chunk_{int(m.group(1)):05d}.npz":
            found[int(m.group(1))] = pathlib.Path(entry.path)
    return dict(sorted(found.items()))


def _chunk_keys(traj):
    return (
        {"index", "params", "result", "t_end", "num_steps", "fingerprint"}
        | {"final_" + v for v in VARIABLES}
        | {"traj_" + v for v in traj}
    )


@dataclasses.dataclass
class _Chunk:
    """What reading a chunk (or nominal) file gave: ``data`` (arrays), or why not: ``damaged``
    (unreadable, truncated, wrong shapes, not a regular file) or ``foreign`` (the differences
    between the identity the file carries and the manifest's)."""

    data: dict | None = None
    damaged: str = ""
    foreign: list = dataclasses.field(default_factory=list)


def _read_chunk(file, rows, manifest, first=None) -> _Chunk:
    """Read a chunk (``first``: its first sample number) or the nominal file (``first=None``) and
    check it: ``rows`` rows of every expected array, the trajectories on ``n_save`` points, the
    sample numbers, and the sweep fingerprint it carries against the manifest's."""
    traj = manifest["trajectories"]
    try:
        raw = _read_regular(file)
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except _NotRegular as err:
        return _Chunk(damaged=str(err))
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile) as err:
        return _Chunk(damaged=f"unreadable or truncated ({type(err).__name__})")
    need = _chunk_keys(traj) - ({"index"} if first is None else set())
    missing = sorted(need - set(d))
    if missing:
        return _Chunk(damaged=f"no {', '.join(missing[:3])}")
    fp = str(d["fingerprint"]) if d["fingerprint"].ndim == 0 else ""
    if fp != manifest["fingerprint"]:
        return _Chunk(foreign=_foreign_diffs(d, manifest))
    k, n_save = len(manifest["param_names"]), manifest["scenario"]["n_save"]
    shapes = {key: (rows,) for key in need if key not in ("fingerprint", "identity")}
    shapes["params"] = (rows, k)
    shapes |= {"traj_" + v: (rows, n_save) for v in traj}
    bad = [key for key, shape in shapes.items() if d[key].shape != shape]
    if bad:
        return _Chunk(damaged=f"wrong shape of {', '.join(sorted(bad)[:3])}")
    if first is not None and not np.array_equal(d["index"], np.arange(first, first + rows)):
        return _Chunk(damaged="sample numbers of another chunk")
    return _Chunk(data=d)


def _foreign_diffs(d, manifest) -> list:
    """What differs between the identity a chunk carries and the manifest's."""
    try:
        theirs = json.loads(str(d["identity"])) if "identity" in d else None
    except (ValueError, RecursionError):
        theirs = None
    if not isinstance(theirs, dict):
        return ["the file carries no readable sweep identity (another hsvjax version?)"]
    return _diff(theirs, _identity(manifest)) or ["fingerprint"]


def _chunk_identity(manifest) -> dict:
    """The arrays every chunk file carries: the sweep fingerprint and its identity (JSON)."""
    return {
        "fingerprint": np.array(manifest["fingerprint"]),
        "identity": np.array(json.dumps(_identity(manifest), sort_keys=True)),
    }


def _set_aside(file, why, suffix="damaged"):
    """Rename a damaged or foreign file to ``<name>.<suffix>-<time>`` (kept, never deleted) and
    say so."""
    target = file.with_name(f"{file.name}.{suffix}-{time.strftime('%Y%m%dT%H%M%S')}")
    k = 1
    while os.path.lexists(target):
        target = file.with_name(f"{file.name}.{suffix}-{time.strftime('%Y%m%dT%H%M%S')}-{k}")
        k += 1
    os.replace(file, target)
    warnings.warn(
        f"sweep: {file} was {why}; kept as {target.name} and computed again.",
        stacklevel=3,
    )


def _compatible(old, new):
    """Manifest differences, less the one a newer hsvjax makes on purpose: result codes appended at
    the end (old codes keep their numbers)."""
    old = dict(old)
    codes_old, codes_new = old.get("result_codes"), new["result_codes"]
    if isinstance(codes_old, list) and codes_new[: len(codes_old)] == codes_old:
        old["result_codes"] = codes_new
    return _diff(old, new)


class _FolderLock:
    """``path/.lock`` held while a sweep writes the folder, by ``fcntl.flock`` on that file: one
    holder at a time, whatever the race (two processes that find a stale lock cannot both take
    it). A second writer is refused; a lock file left by a process that no longer runs (on this
    host) is taken over. A lock file written by a live process that holds no ``flock`` (an earlier
    hsvjax) still refuses."""

    def __init__(self, path: pathlib.Path):
        self.file = path / ".lock"
        self.fd = None

    def _refuse(self, owner):
        raise RuntimeError(
            f"sweep: {self.file.parent} is being written by another sweep (process "
            f"{owner.get('pid', '?')} on {owner.get('host', '?')} since {owner.get('since', '?')}). "
            "Wait for it to finish (then call again to resume), or use another path. If no such "
            f"process runs, delete {self.file}."
        ) from None

    def __enter__(self):
        me = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
        for _ in range(100):  # retried only when the file was replaced while being locked
            try:
                fd = _open_regular(self.file, os.O_RDWR | os.O_CREAT)
            except _NotRegular as err:
                raise ValueError(
                    f"sweep: {err}, not a lock file; remove it (a sweep folder holds regular "
                    "files only)."
                ) from None
            if not _try_lock(fd):
                owner = _owner(fd)
                os.close(fd)
                self._refuse(owner)
            try:  # the file locked must still be the one at the path (not unlinked meanwhile)
                same = os.stat(self.file, follow_symlinks=False).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            owner = _owner(fd)
            if owner:
                if owner.get("host") != me["host"] or (
                    _alive(owner.get("pid")) and owner.get("pid") != me["pid"]
                ):
                    os.close(fd)
                    self._refuse(owner)
                warnings.warn(
                    f"sweep: taking over {self.file} left by process {owner.get('pid')}, "
                    "which no longer runs.",
                    stacklevel=2,
                )
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, json.dumps(me).encode())
            self.fd = fd
            return self
        raise RuntimeError(f"sweep: could not take the lock {self.file}.")

    def __exit__(self, *exc):
        # unlinked while still locked: a process that opened it meanwhile sees another inode
        with _suppress_oserror():
            self.file.unlink()
        os.close(self.fd)
        self.fd = None


def _try_lock(fd) -> bool:
    """Take an exclusive lock on the open file ``fd`` without waiting; False when it is held."""
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        else:  # pragma: no cover - Windows
            import msvcrt

            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
    except OSError:
        return False
    return True


def _owner(fd) -> dict:
    """The JSON a lock file holds (``{}`` when empty or unreadable)."""
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        data = os.read(fd, _MAX_LOCK_BYTES)
        owner = json.loads(data) if data.strip() else {}
    except (OSError, ValueError, RecursionError):
        owner = {"pid": "?", "host": "?", "since": "? (unreadable lock file)"}
    return owner if isinstance(owner, dict) else {}


def _alive(pid) -> bool:
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except (OverflowError, OSError):
        return False
    return True


def _damaged_manifest(mpath, why):
    return ValueError(
        f"sweep: {mpath} is damaged ({why}); the chunks cannot be interpreted without "
        "it. Run the same sweep call with overwrite=True or another path."
    )


def _load_manifest(path: pathlib.Path, own_fingerprint: bool = True) -> dict:
    """The manifest of a sweep folder, checked (``own_fingerprint``: also that its fingerprint is
    that of its entries; a resuming sweep compares every entry with its own instead, to name the
    differences)."""
    mpath = path / "manifest.json"
    try:
        raw = _read_regular(mpath, _MAX_MANIFEST_BYTES)
    except FileNotFoundError:
        raise ValueError(f"{path} is not a sweep folder (no manifest.json).") from None
    except NotADirectoryError:
        raise ValueError(f"{path} is not a sweep folder (not a folder).") from None
    except _NotRegular as err:
        raise _damaged_manifest(mpath, f"{str(err).replace(str(mpath) + ' ', '')}") from None
    except (OSError, ValueError) as err:
        raise _damaged_manifest(mpath, err) from None
    try:
        m = json.loads(raw.decode("utf-8"))
    except RecursionError:
        raise _damaged_manifest(mpath, "nested too deeply to parse") from None
    except (UnicodeDecodeError, ValueError) as err:
        raise _damaged_manifest(mpath, err) from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        got = m.get("format", "no format tag") if isinstance(m, dict) else type(m).__name__
        raise ValueError(
            f"sweep: {path} was written in format {got!r}, this hsvjax reads {FORMAT!r} "
            "(another hsvjax version or not a sweep folder). Load it with the version that "
            "wrote it, or use another path."
        )
    _check_manifest(m, mpath, own_fingerprint)
    return m


def _check_manifest(m, mpath, own_fingerprint=True):
    """The entries a reader relies on, with types and bounds (a ValueError naming the file and
    the entry otherwise). ``n_chunks`` is not trusted: readers use ``ceil(n / chunk_size)`` and
    the chunk files present."""

    def need(cond, what):
        if not cond:
            raise _damaged_manifest(mpath, what)

    is_int = lambda v: isinstance(v, int) and not isinstance(v, bool)
    for k in ("n", "chunk_size", "n_chunks"):
        need(is_int(m.get(k)) and m[k] >= 1, f"{k!r} must be a positive integer")
    sc = m.get("scenario")
    need(isinstance(sc, dict), "no 'scenario' entry")
    need(
        is_int(sc.get("n_save")) and 1 <= sc["n_save"] <= _MAX_SAMPLES_PER_RUN,
        f"'scenario.n_save' must be an integer in 1..{_MAX_SAMPLES_PER_RUN}",
    )
    dur = sc.get("duration")
    need(
        isinstance(dur, (int, float)) and not isinstance(dur, bool) and np.isfinite(dur),
        "'scenario.duration' must be a finite number",
    )
    for k in ("param_names", "result_codes", "trajectories"):
        v = m.get(k)
        need(isinstance(v, list) and all(isinstance(x, str) for x in v), f"{k!r} must be names")
    need(set(m["trajectories"]) <= set(VARIABLES), "unknown 'trajectories'")
    need(isinstance(m.get("fingerprint"), str), "no sweep 'fingerprint'")
    for k in ("controller", "model"):
        need(isinstance(m.get(k), dict), f"no {k!r} entry")
    if own_fingerprint:
        need(
            m["fingerprint"] == _sweep_fingerprint(_identity(m)),
            "its 'fingerprint' does not match its entries: edited by hand?",
        )


# ---- results ------------------------------------------------------------------------------------


class SweepResult:
    """The results of a sweep folder, loaded as numpy arrays (what :func:`sweep` returns; also
    :func:`load_sweep`).

    Attributes: ``path``, ``manifest`` (dict), ``param_names``, ``params`` ``(n_done, k)``,
    ``index`` (sample numbers, sorted), ``result`` (SimResult codes; ``result_names`` maps them to
    names), ``ok`` (successful runs), ``t_end`` (s), ``num_steps``, ``final`` (dict: variable ->
    ``(n_done,)``), ``traj`` (dict: variable -> ``(n_done, n_save)``), ``ts`` (s), ``nominal``
    (dict with ``final``, ``traj``, ``params``, ``result`` of the nominal run), ``n`` (requested),
    ``n_done``, ``n_ok``, ``n_failed``, ``complete``, ``damaged`` (chunk files left out as unreadable).
    Runs of a non-physical draw (e.g. a negative mass) have ``result`` ``nonphysical_vehicle``.

    ``out["gamma_final"]`` (or ``out["gamma"]``) is the final value of every finished run (NaN
    where failed); ``out["fuel_fraction"]`` a parameter column; :meth:`values` drops failed runs.
    :meth:`to_xarray` (an ``xarray.Dataset`` on ``sample`` and ``time``) and :meth:`to_dataframe`
    (a ``pandas.DataFrame`` of the per-sample scalars) give the same numbers as tables (the extra
    ``tables``: ``pip install "hsvjax[tables]"``).
    """

    def __init__(self, path):
        self.path = pathlib.Path(path)
        self.manifest = _load_manifest(self.path)
        m = self.manifest
        self.n, self.param_names, self.result_names = (
            m["n"],
            tuple(m["param_names"]),
            tuple(m["result_codes"]),
        )
        self.ts = np.linspace(0.0, m["scenario"]["duration"], m["scenario"]["n_save"])
        parts, self.damaged = [], []
        n_chunks = -(-m["n"] // m["chunk_size"])  # not the manifest's n_chunks (a mere copy)
        for c, file in _present_chunks(self.path, n_chunks).items():
            start = c * m["chunk_size"]
            got = _read_chunk(file, min(m["chunk_size"], m["n"] - start), m, start)
            if got.foreign:
                raise ValueError(
                    f"load_sweep: {file} belongs to another sweep than {self.path / 'manifest.json'}"
                    " describes:\n  " + "\n  ".join(got.foreign[:8]) + "\nMove it out of the "
                    "folder, or call hsvjax.sweep with this folder's arguments: it sets such "
                    "files aside and computes them again."
                )
            if got.data is None:
                self.damaged.append(file.name)
            else:
                parts.append(got.data)
        if self.damaged:
            warnings.warn(
                f"sweep: {len(self.damaged)} damaged chunk file(s) in {self.path} left out "
                f"({', '.join(self.damaged[:3])}{'...' if len(self.damaged) > 3 else ''}); call "
                "hsvjax.sweep with the same arguments to compute them again.",
                stacklevel=2,
            )
        k = len(self.param_names)
        cat = lambda key, shape: (
            np.concatenate([p[key] for p in parts]) if parts else np.zeros(shape)
        )
        self.index = cat("index", (0,)).astype(np.int64)
        self.params = cat("params", (0, k))
        self.result = cat("result", (0,)).astype(np.int64)
        self.t_end = cat("t_end", (0,))
        self.num_steps = cat("num_steps", (0,))
        self.final = {v: cat("final_" + v, (0,)) for v in VARIABLES}
        self.traj = {v: cat("traj_" + v, (0, len(self.ts))) for v in m["trajectories"]}
        self.ok = self.result == 0
        for v in self.final.values():  # a failed run has no final value (e.g. a failed trim)
            v[~self.ok] = np.nan
        nom_path = self.path / "nominal.npz"
        self.nominal = None
        got = _read_chunk(nom_path, 1, m) if os.path.lexists(nom_path) else _Chunk()
        if got.foreign:
            raise ValueError(
                f"load_sweep: {nom_path} belongs to another sweep than the manifest describes:"
                "\n  " + "\n  ".join(got.foreign[:8]) + "\nMove it out of the folder, or call "
                "hsvjax.sweep with this folder's arguments to compute it again."
            )
        d = got.data
        if d is not None:
            self.nominal = {
                "params": d["params"][0],
                "result": int(d["result"][0]),
                "final": {v: float(d["final_" + v][0]) for v in VARIABLES},
                "traj": {v: d["traj_" + v][0] for v in m["trajectories"]},
            }

    @property
    def n_done(self):
        return int(self.index.size)

    @property
    def n_ok(self):
        return int(np.sum(self.ok))

    @property
    def n_failed(self):
        return self.n_done - self.n_ok

    @property
    def complete(self):
        return self.n_done == self.n

    def failures(self) -> dict[str, int]:
        """Number of runs per unsuccessful SimResult name."""
        return {
            name: int(np.sum(self.result == i))
            for i, name in enumerate(self.result_names)
            if i != 0 and np.any(self.result == i)
        }

    def __getitem__(self, name):
        if name in self.param_names:
            return self.params[:, self.param_names.index(name)]
        base = name[:-6] if name.endswith("_final") else name
        if base in self.final:
            return self.final[base]
        if name in ("t_end", "num_steps", "result"):
            return getattr(self, name)
        raise KeyError(
            f"{name!r}: not a parameter ({', '.join(self.param_names)}) nor an output "
            f"({', '.join(v + '_final' for v in VARIABLES)})."
        )

    def values(self, name, ok_only=True):
        """``self[name]`` over the successful runs only (default) or all finished runs."""
        v = self[name]
        return v[self.ok] if ok_only else v

    def nominal_value(self, name):
        base = name[:-6] if name.endswith("_final") else name
        if self.nominal is None:
            raise ValueError("this sweep folder has no nominal run (nominal.npz).")
        return self.nominal["final"][base]

    # ---- tables (pandas / xarray; the extra "tables") ---------------------------------------------

    def _table_names(self) -> None:
        """Refuse input names that would hide an output column of the tables."""
        taken = {"sample", "time", "result", "result_code", "ok", "t_end", "num_steps"}
        taken |= {v + "_final" for v in VARIABLES} | set(self.traj)
        clash = sorted(set(self.param_names) & taken)
        if clash:
            raise ValueError(
                f"sweep tables: the uncertain input(s) {', '.join(clash)} have the name of an "
                "output column; rename the Param(s) of the model."
            )

    def _table_attrs(self) -> dict:
        """The manifest as netCDF-storable attributes (strings and numbers): the identity
        entries flattened, and the whole manifest as JSON under ``manifest``."""
        m = self.manifest
        sc, ctrl = m.get("scenario", {}), m.get("controller", {})
        veh, model = m.get("vehicle") or {}, m.get("model", {})
        attrs = {
            "format": str(m.get("format", "")),
            "path": str(self.path),
            "fingerprint": m["fingerprint"],
            "n": int(self.n),
            "n_done": self.n_done,
            "n_failed": self.n_failed,
            "chunk_size": int(m["chunk_size"]),
            "key_data": json.dumps(m.get("key_data")),
            "key_impl": str(m.get("key_impl", "")),
            "scenario": str(sc.get("name", "")),
            "scenario_duration": float(sc["duration"]),
            "scenario_n_save": int(sc["n_save"]),
            "scenario_fingerprint": str(sc.get("fingerprint", "")),
            "controller": str(ctrl.get("type", "")),
            "controller_variant": str(ctrl.get("variant", "")),
            "vehicle": str(veh.get("name", "")) if isinstance(veh, dict) else "",
            "model": str(model.get("name", "")),
            "code_fingerprint": str((m.get("code") or {}).get("hsvjax", "")),
        }
        versions = m.get("versions")
        for k, v in (versions if isinstance(versions, dict) else {}).items():
            attrs[f"version_{k}"] = str(v)
        attrs["manifest"] = json.dumps(m, sort_keys=True)
        return attrs

    def _result_labels(self) -> np.ndarray:
        names = np.asarray(self.result_names + ("?",))
        codes = np.where(
            (self.result >= 0) & (self.result < len(self.result_names)), self.result, -1
        )
        return names[codes].astype(str)

    def to_xarray(self, nominal: bool = True):
        """The sweep as an :class:`xarray.Dataset` (needs ``pip install "hsvjax[tables]"``).

        Dimensions ``sample`` (the finished runs; coordinate: their sample numbers, ``index``)
        and ``time`` (coordinate: the save grid ``ts``, s). Variables on ``sample``: every
        uncertain input by name (``params`` columns), ``<var>_final`` for every saved variable
        (NaN where the run failed), ``t_end``, ``num_steps``, ``result`` (the SimResult name),
        ``result_code`` (its number) and ``ok``; on ``(sample, time)``: the saved trajectories
        under their variable name (``gamma``, ``mach``, ...). With ``nominal`` (and a nominal run
        in the folder): ``nominal_<input>``, ``nominal_<var>_final``, ``nominal_result`` (scalars)
        and ``nominal_<var>`` (on ``time``). Units are in each variable's ``units`` attribute;
        the Dataset's attributes are the manifest's (key, n, scenario, controller, model,
        versions, fingerprint; ``manifest`` holds all of it as JSON).

        The arrays are this object's, not copies, and read-only: ``ds.to_netcdf("sweep.nc")``
        (h5netcdf or netCDF4 installed) writes it; the sweep folder stays the record."""
        try:
            import xarray as xr
        except ImportError as err:
            raise ImportError(
                'SweepResult.to_xarray needs xarray: pip install "hsvjax[tables]" '
                "(or pip install xarray)."
            ) from err
        self._table_names()
        units = self.manifest.get("units") or {}

        def ro(a):
            a = np.asarray(a).view()
            a.flags.writeable = False
            return a

        def var(dims, a, unit=None, **attrs):
            if unit is not None:
                attrs["units"] = unit
            return xr.Variable(dims, ro(a), attrs)

        data: dict = {}
        for j, name in enumerate(self.param_names):
            data[name] = var(("sample",), self.params[:, j], description="uncertain input")
        for v in VARIABLES:
            data[v + "_final"] = var(("sample",), self.final[v], units.get(v))
        data["t_end"] = var(("sample",), self.t_end, "s")
        data["num_steps"] = var(("sample",), self.num_steps)
        data["result"] = var(("sample",), self._result_labels())
        data["result_code"] = var(("sample",), self.result, description="SimResult code")
        data["ok"] = var(("sample",), self.ok)
        for v, a in self.traj.items():
            data[v] = var(("sample", "time"), a, units.get(v))
        if nominal and self.nominal is not None:
            nom = self.nominal
            for j, name in enumerate(self.param_names):
                data["nominal_" + name] = var((), nom["params"][j])
            for v in VARIABLES:
                data[f"nominal_{v}_final"] = var((), nom["final"][v], units.get(v))
            code = nom["result"]
            label = self.result_names[code] if 0 <= code < len(self.result_names) else "?"
            data["nominal_result"] = var((), np.asarray(label))
            for v, a in nom["traj"].items():
                data["nominal_" + v] = var(("time",), a, units.get(v))
        coords = {
            "sample": var(("sample",), self.index, description="sample number (key, i)"),
            "time": var(("time",), self.ts, "s"),
        }
        return xr.Dataset(data, coords=coords, attrs=self._table_attrs())

    def to_dataframe(self):
        """The per-sample scalars as a :class:`pandas.DataFrame`, one row per finished run
        (needs ``pip install "hsvjax[tables]"``).

        Index ``sample`` (the sample numbers); columns: every uncertain input by name,
        ``<var>_final`` for every saved variable (NaN where the run failed), ``t_end``,
        ``num_steps``, ``result`` (the SimResult name, a categorical whose categories are all the
        result names in code order, so ``df.result.cat.codes`` are the codes) and ``ok``.
        ``df.attrs`` holds the manifest's entries (as in :meth:`to_xarray`). Trajectories are in
        :meth:`to_xarray`. ``df.to_parquet("sweep.parquet")`` (pyarrow installed) writes it."""
        try:
            import pandas as pd
        except ImportError as err:
            raise ImportError(
                'SweepResult.to_dataframe needs pandas: pip install "hsvjax[tables]" '
                "(or pip install pandas)."
            ) from err
        self._table_names()
        cols: dict = {name: self.params[:, j] for j, name in enumerate(self.param_names)}
        cols |= {v + "_final": self.final[v] for v in VARIABLES}
        cols["t_end"] = self.t_end
        cols["num_steps"] = self.num_steps
        known = (self.result >= 0) & (self.result < len(self.result_names))
        cols["result"] = pd.Categorical.from_codes(
            np.where(known, self.result, -1), categories=list(self.result_names)
        )
        cols["ok"] = self.ok
        df = pd.DataFrame(cols, index=pd.Index(self.index, name="sample"), copy=True)
        df.attrs = self._table_attrs()
        return df

    def __repr__(self):
        m = self.manifest
        return (
            f"SweepResult({str(self.path)!r}: {self.n_done}/{self.n} runs, {self.n_failed} failed, "
            f"scenario {m['scenario'].get('name', '?')}, controller "
            f"{m['controller'].get('type', '?')} {m['controller'].get('variant', '')}, "
            f"model {m['model'].get('name', '?')})"
        )


def load_sweep(path) -> SweepResult:
    """Load a sweep folder written by :func:`sweep` (complete or not)."""
    return SweepResult(path)
