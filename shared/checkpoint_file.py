"""Reading a socnav checkpoint without torch, for the services whose models run in numpy.

A checkpoint (``shared.model.save_checkpoint``) is a file of ``torch.save``: a zip archive holding
the pickled payload (``data.pkl``) and one raw little-endian buffer per tensor (``data/<key>``).
The local planners run their networks in numpy, so loading torch (about 180 MB of resident
memory) only to read their weights would put every process that drives the robot over its memory
budget. :func:`read_checkpoint` reads the same file with the standard library and numpy: a
restricted unpickler that knows only the four names such a payload uses (an ordered dict, float
and integer storages, the tensor rebuild) and refuses any other, so a crafted file cannot run code.
It checks everything about a checkpoint that does not need a torch module: the keys, version, role
and kind, the weights checksum (the same SHA-256 over names, shapes and bytes) and the normaliser;
``shared.model.load_checkpoint`` reads through it and then builds the network, and
:func:`linears` checks the layer shapes against the config for the numpy planners.
``tests/test_checkpoint_file.py`` holds it to ``torch.load`` on every shipped checkpoint.
"""

from __future__ import annotations

import collections
import hashlib
import io
import math
import pickle
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.errors import SocnavError

CHECKPOINT_VERSION = 1
KINDS = ("cnp", "ffnn")
"""Model kinds a checkpoint may hold (``shared.model.MODEL_TYPES``)."""
REQUIRED = ("checkpoint_version", "role", "kind", "config", "normaliser", "meta", "state_dict", "weights_sha256")

_STORAGES = {"FloatStorage": (np.float32, "torch.float32"), "DoubleStorage": (np.float64, "torch.float64"),
             "LongStorage": (np.int64, "torch.int64"), "IntStorage": (np.int32, "torch.int32")}
_BY_DTYPE = {np.dtype(dtype): name for dtype, name in _STORAGES.values()}


class CheckpointError(SocnavError, ValueError):
    """A checkpoint is missing, corrupt, of the wrong kind or does not match its config."""


@dataclass(frozen=True)
class NormStats:
    """Input and output normalisation of a checkpoint (mean and std per column)."""

    u_mean: list[float]
    u_std: list[float]
    y_mean: list[float]
    y_std: list[float]


@dataclass
class CheckpointData:
    """A checkpoint as plain data: its config and normaliser as read, its weights as numpy arrays."""

    role: str
    kind: str
    config: dict[str, Any]
    normaliser: NormStats
    meta: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def weights_digest(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over the weights as ``shared.model.weights_digest`` computes it (torch dtype names)."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}:{tuple(array.shape)}:{_BY_DTYPE[array.dtype]}".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


class _Unpickler(pickle.Unpickler):
    """The payload's pickle with storages read from the archive; any other global is refused."""

    def __init__(self, data: bytes, archive: zipfile.ZipFile, prefix: str):
        super().__init__(io.BytesIO(data))
        self._archive, self._prefix = archive, prefix

    def find_class(self, module: str, name: str):
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor
        if module == "torch" and name in _STORAGES:
            return name
        raise pickle.UnpicklingError(f"global {module}.{name} is not allowed in a checkpoint")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage" and pid[1] in _STORAGES):
            raise pickle.UnpicklingError(f"unknown persistent id {pid!r:.80}")
        _, storage, key, _location, count = pid
        raw = self._archive.read(f"{self._prefix}/data/{key}")
        return np.frombuffer(raw, dtype=np.dtype(_STORAGES[storage][0]).newbyteorder("<"), count=int(count))


def _rebuild_tensor(storage: np.ndarray, offset: int, size: tuple, stride: tuple, *_rest) -> np.ndarray:
    if not size:
        return storage[offset:offset + 1].reshape(()).astype(storage.dtype.newbyteorder("="))
    strides = tuple(int(s) * storage.itemsize for s in stride)
    view = np.lib.stride_tricks.as_strided(storage[offset:], shape=tuple(size), strides=strides)
    return np.array(view, dtype=storage.dtype.newbyteorder("="))


def _load_payload(path: Path) -> Any:
    with zipfile.ZipFile(path) as archive:
        pickles = [n for n in archive.namelist() if re.fullmatch(r"[^/]+/data\.pkl", n)]
        if len(pickles) != 1:
            raise ValueError("no single data.pkl")
        prefix = pickles[0].split("/")[0]
        order = f"{prefix}/byteorder"
        if order in archive.namelist() and archive.read(order).strip() != b"little":
            raise ValueError("big-endian storages")
        return _Unpickler(archive.read(pickles[0]), archive, prefix).load()


def read_checkpoint(path: str | Path, role: str | None = None, kind: str | None = None) -> CheckpointData:
    """Read and check a checkpoint without torch; ``role``/``kind`` must match if given."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        payload = _load_payload(path)
    except Exception as exc:  # noqa: BLE001 - zip, pickle and numpy raise many types for corrupt files
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from None
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: not a socnav checkpoint")
    missing = [k for k in REQUIRED if k not in payload]
    if missing:
        raise CheckpointError(f"{path}: missing {missing[0]!r}: not a socnav checkpoint")
    if payload["checkpoint_version"] != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {payload['checkpoint_version']!r} unsupported "
                              f"(supported: {CHECKPOINT_VERSION})")
    if role is not None and payload["role"] != role:
        raise CheckpointError(f"{path}: is a {payload['role']!r} model, expected {role!r}")
    if payload["kind"] not in KINDS or (kind is not None and payload["kind"] != kind):
        raise CheckpointError(f"{path}: model kind {payload['kind']!r}, expected {kind or list(KINDS)}")
    arrays = payload["state_dict"]
    if not isinstance(arrays, dict) or not all(isinstance(v, np.ndarray) for v in arrays.values()):
        raise CheckpointError(f"{path}: state_dict: not a dict of tensors")
    if weights_digest(arrays) != payload["weights_sha256"]:
        raise CheckpointError(f"{path}: weights checksum mismatch: the file is corrupted")
    config = dict(payload["config"])
    try:
        normaliser = NormStats(**{k: [float(v) for v in values] for k, values in dict(payload["normaliser"]).items()})
        in_dim, out_dim = int(config["in_dim"]), int(config["out_dim"])
    except (TypeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: config or normaliser unreadable: {str(exc)[:200]}") from None
    for name, dim in (("u_mean", "in_dim"), ("u_std", "in_dim"), ("y_mean", "out_dim"), ("y_std", "out_dim")):
        width = in_dim if dim == "in_dim" else out_dim
        if len(getattr(normaliser, name)) != width:
            raise CheckpointError(f"{path}: normaliser.{name} has the wrong length for {dim} {width}")
    if not all(math.isfinite(v) for values in vars(normaliser).values() for v in values):
        raise CheckpointError(f"{path}: normaliser holds non-finite values")
    return CheckpointData(role=str(payload["role"]), kind=str(payload["kind"]), config=config,
                          normaliser=normaliser, meta=dict(payload["meta"]), arrays=dict(arrays))


def linears(checkpoint: CheckpointData, prefix: str, path: str | Path, in_width: int | None = None,
            out_width: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """The affine layers ``prefix.<i>.weight`` / ``.bias`` of a ``torch.nn.Sequential`` (ReLU
    between them) as float64 (weight (out, in), bias (out,)), in order; their shapes must chain and,
    if given, start at ``in_width`` and end at ``out_width``."""
    pattern = re.compile(rf"{re.escape(prefix)}\.(\d+)\.weight")
    indices = sorted(int(m.group(1)) for name in checkpoint.arrays if (m := pattern.fullmatch(name)))
    layers = []
    for i in indices:
        weight = checkpoint.arrays[f"{prefix}.{i}.weight"]
        bias = checkpoint.arrays.get(f"{prefix}.{i}.bias")
        if weight.ndim != 2 or bias is None or bias.shape != (weight.shape[0],):
            raise CheckpointError(f"{path}: state_dict.{prefix}.{i}: weight {weight.shape} and bias "
                                  f"{None if bias is None else bias.shape} do not form a layer")
        if layers and layers[-1][0].shape[0] != weight.shape[1]:
            raise CheckpointError(f"{path}: state_dict.{prefix}.{i}.weight takes {weight.shape[1]} inputs, "
                                  f"the layer before gives {layers[-1][0].shape[0]}")
        layers.append((weight.astype(np.float64), bias.astype(np.float64)))
    if not layers:
        raise CheckpointError(f"{path}: state_dict: no layers under {prefix!r}")
    if in_width is not None and layers[0][0].shape[1] != in_width:
        raise CheckpointError(f"{path}: state_dict.{prefix}.{indices[0]}.weight takes {layers[0][0].shape[1]} "
                              f"inputs, the config gives {in_width}")
    if out_width is not None and layers[-1][0].shape[0] != out_width:
        raise CheckpointError(f"{path}: state_dict.{prefix}.{indices[-1]}.weight gives {layers[-1][0].shape[0]} "
                              f"outputs, the config needs {out_width}")
    return layers
