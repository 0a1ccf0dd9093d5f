"""SISC dictionary files: one ``.npz`` with the arrays and a JSON metadata string.

Layout (format version 1):

``atoms``    (n_dims, n_bases, q, n_rings) float64
``mean``     (n_dims,) float64
``scale``    (n_dims,) float64
``history``  (n_dims, n_iter) float64
``metadata`` 0-d unicode array holding a JSON object with ``format``
             (``"sirf-dictionary"``), ``format_version``, ``sirf_viewer_version``, the
             dictionary parameters (``lam``, ``rho``, ``n_samples``, ``n_dims``, ``n_bases``,
             ``q``, ``n_rings``), ``learning`` (the learning parameters) and ``user``
             (the caller's metadata, e.g. hashes of the training meshes).

Files are written to a temporary file beside the target and renamed onto it.
:func:`load_dictionary` refuses anything it cannot trust with :class:`DictionaryError`.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from typing import Any

import numpy as np

from sirf_viewer.engine.coding.sisc import Dictionary

FORMAT = "sirf-dictionary"
FORMAT_VERSION = 1
ARRAYS = ("atoms", "mean", "scale", "history")


class DictionaryError(ValueError):
    """A dictionary file cannot be used; the message names the file and the problem."""


def _package_version() -> str:
    import sirf_viewer

    return str(getattr(sirf_viewer, "__version__", "unknown"))


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def save_dictionary(path: str | os.PathLike, dictionary: Dictionary, metadata: dict | None = None) -> None:
    """Write ``dictionary`` to ``path`` (one .npz), atomically.

    Parameters
    ----------
    path : str or PathLike
        Target file; ``.npz`` is the expected suffix.
    dictionary : Dictionary
    metadata : dict or None
        JSON-serialisable information stored under ``"user"`` (training mesh names and
        hashes, command line, ...).
    """
    path = os.fspath(path)
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "sirf_viewer_version": _package_version(),
        "lam": float(dictionary.lam),
        "rho": float(dictionary.rho),
        "n_samples": int(dictionary.n_samples),
        "n_dims": dictionary.n_dims,
        "n_bases": dictionary.n_bases,
        "q": dictionary.q,
        "n_rings": dictionary.n_rings,
        "learning": _jsonable(dictionary.params),
        "user": _jsonable(metadata or {}),
    }
    try:
        text = json.dumps(meta, sort_keys=True)
    except TypeError as exc:
        raise DictionaryError(f"{path}: metadata is not JSON-serialisable ({exc})") from exc
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=folder)
    try:
        with os.fdopen(fd, "wb") as handle:
            np.savez(
                handle,
                atoms=np.asarray(dictionary.atoms, np.float64),
                mean=np.asarray(dictionary.mean, np.float64),
                scale=np.asarray(dictionary.scale, np.float64),
                history=np.asarray(dictionary.history, np.float64),
                metadata=np.array(text),
            )
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


#: the largest total size of a dictionary's arrays, uncompressed, that is read by default
MAX_DICTIONARY_BYTES = 1 << 30
#: the largest metadata member (a JSON string) that is read
MAX_METADATA_BYTES = 1 << 20


def inspect_npz(path: str, max_bytes: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shapes and dtypes of the arrays of an ``.npz`` file, read from the ``.npy`` headers only.

    Nothing but the zip directory and each member's header is read: a file whose arrays would
    take more than ``max_bytes`` in memory (a zip bomb, a lying header) is refused before any
    array is inflated.

    Returns
    -------
    dict
        ``{name: (shape, dtype)}`` for every ``name.npy`` member.

    Raises
    ------
    ValueError
        (:class:`DictionaryError`) naming the file and the problem: not a zip archive (a plain
        ``.npy`` is named as such), a member that is not an ``.npy`` array, object arrays, or
        arrays larger than ``max_bytes`` in total.
    """
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as handle:
            magic = handle.read(6)
        if magic == b"\x93NUMPY":
            raise DictionaryError(f"{path}: a plain .npy array, not a .npz file (use the .npz written by sirf learn)")
        raise DictionaryError(f"{path}: not a .npz file (not a zip archive)")
    out: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
    total = 0
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            if not info.filename.endswith(".npy"):
                continue
            name = info.filename[:-4]
            with archive.open(info) as member:
                try:
                    version = np.lib.format.read_magic(member)
                    read_header = (
                        np.lib.format.read_array_header_1_0
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0
                    )
                    shape, _, dtype = read_header(member)
                except ValueError as exc:
                    raise DictionaryError(f"{path}: member {info.filename} is not a .npy array ({exc})") from None
            if dtype.hasobject:
                raise DictionaryError(f"{path}: array {name!r} holds Python objects; refused (nothing is unpickled)")
            n_bytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
            total += max(n_bytes, int(info.file_size))
            out[name] = (tuple(int(n) for n in shape), dtype)
    if total > max_bytes:
        raise DictionaryError(
            f"{path}: its arrays would take {total / 2**20:.0f} MiB in memory, more than the "
            f"limit of {max_bytes / 2**20:.0f} MiB; refused before reading them"
        )
    return out


def _read(path: str, max_bytes: int | None = None) -> tuple[dict, dict]:
    if not os.path.exists(path):
        raise DictionaryError(f"{path}: no such file")
    if os.path.isdir(path):
        raise DictionaryError(f"{path}: is a folder, not a dictionary file")
    limit = MAX_DICTIONARY_BYTES if max_bytes is None else int(max_bytes)
    try:
        headers = inspect_npz(path, limit)
        missing = [n for n in (*ARRAYS, "metadata") if n not in headers]
        if missing:
            raise DictionaryError(f"{path}: missing array(s) {', '.join(missing)}; not a SI-RF dictionary")
        meta_shape, meta_dtype = headers["metadata"]
        if meta_shape != () or meta_dtype.kind != "U" or meta_dtype.itemsize > MAX_METADATA_BYTES:
            raise DictionaryError(
                f"{path}: the metadata is not a JSON string of at most {MAX_METADATA_BYTES // 2**10} KiB"
            )
        with np.load(path, allow_pickle=False) as data:
            text = str(data["metadata"][()])
            meta = _parse_metadata(path, text)
            _check_headers(path, headers, meta)
            arrays = {n: np.array(data[n]) for n in ARRAYS}
    except DictionaryError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as exc:
        raise DictionaryError(f"{path}: corrupt or truncated dictionary file ({type(exc).__name__}: {exc})") from exc
    return arrays, meta


def _parse_metadata(path: str, text: str) -> dict:
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DictionaryError(f"{path}: metadata is not valid JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise DictionaryError(f"{path}: metadata is not a JSON object")
    return meta


def _check_headers(path: str, headers: dict, meta: dict) -> None:
    """The array shapes the metadata promises, checked on the headers before reading."""
    keys = ("n_dims", "n_bases", "q", "n_rings")
    try:
        expected = tuple(int(meta[k]) for k in keys)
    except (KeyError, TypeError, ValueError):
        return  # _validate names the missing key
    if headers["atoms"][0] != expected:
        raise DictionaryError(f"{path}: array 'atoms' has shape {headers['atoms'][0]}, metadata says {expected}")


def _validate(path: str, arrays: dict, meta: dict) -> None:
    if meta.get("format") != FORMAT:
        raise DictionaryError(f"{path}: not a SI-RF dictionary (format {meta.get('format')!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise DictionaryError(
            f"{path}: format version {meta.get('format_version')!r} is not supported "
            f"(this sirf-viewer reads version {FORMAT_VERSION})"
        )
    keys = ("n_dims", "n_bases", "q", "n_rings", "n_samples")
    for key in (*keys, "lam", "rho"):
        if key not in meta:
            raise DictionaryError(f"{path}: metadata lacks {key!r}")
    try:
        n_dims, n_bases, q, n_rings, n_samples = (int(meta[k]) for k in keys)
        lam, rho = float(meta["lam"]), float(meta["rho"])
    except (TypeError, ValueError) as exc:
        raise DictionaryError(f"{path}: metadata has a non-numeric parameter ({exc})") from exc
    expected = {"atoms": (n_dims, n_bases, q, n_rings), "mean": (n_dims,), "scale": (n_dims,)}
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise DictionaryError(f"{path}: array {name!r} has shape {arrays[name].shape}, metadata says {shape}")
    if arrays["history"].ndim != 2 or arrays["history"].shape[0] not in (0, n_dims):
        raise DictionaryError(f"{path}: array 'history' has shape {arrays['history'].shape}")
    if not 1 <= q <= n_samples:
        raise DictionaryError(f"{path}: atom length q={q} does not fit n_samples={n_samples}")
    for name in ("atoms", "mean", "scale"):
        if not np.issubdtype(arrays[name].dtype, np.floating) or not np.all(np.isfinite(arrays[name])):
            raise DictionaryError(f"{path}: array {name!r} holds NaN, infinite or non-float values")
    if np.any(arrays["scale"] <= 0):
        raise DictionaryError(f"{path}: array 'scale' has non-positive entries")
    norms = np.sqrt(np.sum(arrays["atoms"] ** 2, axis=(2, 3)))
    if np.any(norms > 1.0 + 1e-6):
        raise DictionaryError(f"{path}: {int(np.sum(norms > 1 + 1e-6))} atom(s) have norm > 1")
    if not (lam > 0 and rho > 0 and np.isfinite(lam) and np.isfinite(rho)):
        raise DictionaryError(f"{path}: lam={lam} and rho={rho} must be positive")


def load_dictionary(path: str | os.PathLike, max_bytes: int | None = None) -> Dictionary:
    """Read a dictionary written by :func:`save_dictionary`.

    ``max_bytes``: the most memory its arrays may take (default :data:`MAX_DICTIONARY_BYTES`),
    checked on the ``.npy`` headers inside the ``.npz`` before any array is read.

    Raises
    ------
    DictionaryError
        When the file is missing, corrupt, truncated, of another format version, lacks an
        array, disagrees with its metadata, or holds NaN atoms.
    """
    path = os.fspath(path)
    arrays, meta = _read(path, max_bytes)
    _validate(path, arrays, meta)
    return Dictionary(
        atoms=arrays["atoms"].astype(np.float64),
        lam=float(meta["lam"]),
        n_samples=int(meta["n_samples"]),
        mean=arrays["mean"].astype(np.float64),
        scale=arrays["scale"].astype(np.float64),
        rho=float(meta["rho"]),
        history=arrays["history"].astype(np.float64),
        params=dict(meta.get("learning", {})),
    )


def load_metadata(path: str | os.PathLike) -> dict:
    """The JSON metadata of a dictionary file (validated like :func:`load_dictionary`)."""
    path = os.fspath(path)
    arrays, meta = _read(path)
    _validate(path, arrays, meta)
    return meta


def check_compatible(dictionary: Dictionary, n_rings: int, n_samples: int, n_dims: int | None = None) -> None:
    """Raise :class:`DictionaryError` unless ring descriptors of this shape can be coded.

    Parameters
    ----------
    n_rings, n_samples : int
        Nr and Ns of the ring descriptors to code.
    n_dims : int or None
        Number of descriptor channels, checked when given.
    """
    problems = []
    if int(n_rings) != dictionary.n_rings:
        problems.append(f"n_rings={n_rings} (dictionary: {dictionary.n_rings})")
    if int(n_samples) != dictionary.n_samples:
        problems.append(f"n_samples={n_samples} (dictionary: {dictionary.n_samples})")
    if n_dims is not None and int(n_dims) != dictionary.n_dims:
        problems.append(f"n_dims={n_dims} (dictionary: {dictionary.n_dims})")
    if problems:
        raise DictionaryError("dictionary does not fit these rings: " + ", ".join(problems))
