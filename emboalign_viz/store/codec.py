"""A generic, lossless serializer for the frozen dataclasses of `pipeline.core.types`.

`encode(obj)` turns a value into a JSON tree, a dict of numpy arrays (for one ``.npz``) and a dict
of side files (PNG, NPY, MP4, program source) that make a session readable by other tools. Every
non-JSON value is a tagged object:

    {"__type__": "Keypoints", "fields": {...}}      a registered dataclass ("unchecked": fields whose
                                                    saved value did not match the annotation)
    {"__ndarray__": key, "dtype": "<f8", "shape": [K, 3]}   an array in the npz (any non-object dtype)
    {"__npscalar__": key}                           a numpy scalar, a 0-d array in the npz
    {"__bytes__": key}                              bytes, a uint8 array in the npz
    {"__tuple__": [...]}                            a tuple (lists stay JSON arrays)
    {"__dict__": [[k, v], ...]}                     a dict with a non-str key (or a "__" key)
    {"__float__": "nan" | "inf" | "-inf"}           a non-finite float
    {"__file__": name, "format": fmt}               a side file in the same version folder

`decode(tree, ...)` inverts it and checks each dataclass field against its annotation, so a file
edited by hand fails with a `SessionError` naming the file and the field. `outputs_equal(a, b)` is
the equality that "lossless" means.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import re
import types
import typing
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

import pipeline.core.config as _config
import pipeline.core.types as _types
from emboalign_viz.store import consistency
from emboalign_viz.store.schema import SessionError
from pipeline.core.video import decode_mp4

_REGISTRY: dict[str, type] = {}


def register_type(cls: type) -> type:
    """Make a dataclass (de)serializable by its class name; usable as a decorator."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"register_type: {cls!r} is not a dataclass.")
    other = _REGISTRY.get(cls.__name__)
    if other is not None and other is not cls:
        raise TypeError(f"register_type: a different class named {cls.__name__} is already registered.")
    _REGISTRY[cls.__name__] = cls
    return cls


for _module in (_types, _config):
    for _obj in vars(_module).values():
        if isinstance(_obj, type) and dataclasses.is_dataclass(_obj) and _obj.__module__ == _module.__name__:
            register_type(_obj)


def registered_types() -> dict[str, type]:
    """The dataclasses the codec stores by class name (a copy of the registry)."""
    return dict(_REGISTRY)


# ----------------------------------------------------------------------------------------------
# Encoding
# ----------------------------------------------------------------------------------------------

_KEY_RE = re.compile(r"[^A-Za-z0-9_.\-\[\]]")


class Encoder:
    """Collects the arrays and side files of one stage output while building its JSON tree."""

    def __init__(self, side_files: bool = True, verify_video: bool = True) -> None:
        self.arrays: dict[str, np.ndarray] = {}
        self.files: dict[str, bytes] = {}
        self.side_files = side_files
        self.verify_video = verify_video

    def add_array(self, path: str, arr: np.ndarray) -> str:
        """Keep ``arr`` for the npz under a key made from its tree path (unique); returns the key."""
        key = _KEY_RE.sub("_", path) or "array"
        base, n = key, 1
        while key in self.arrays:
            n += 1
            key = f"{base}~{n}"
        self.arrays[key] = arr
        return key

    def add_file(self, name: str, data: bytes) -> str:
        """Keep ``data`` as a side file named ``name`` (numbered if taken); returns the name used."""
        stem, dot, ext = name.rpartition(".")
        base, n = (stem, 1) if dot else (name, 1)
        while name in self.files:
            n += 1
            name = f"{base}_{n}.{ext}" if dot else f"{base}_{n}"
        self.files[name] = data
        return name

    def encode(self, value: Any, path: str = "value") -> Any:
        """The JSON tree of ``value``; ``path`` names it in errors and array keys."""
        if value is None or isinstance(value, (bool, str)):
            return value
        if isinstance(value, np.ndarray):
            if value.dtype.hasobject:
                raise TypeError(f"{path}: arrays of dtype object cannot be stored losslessly without pickle.")
            key = self.add_array(path, value)
            return {"__ndarray__": key, "dtype": value.dtype.str, "shape": list(value.shape)}
        if isinstance(value, np.generic):
            return {"__npscalar__": self.add_array(path, np.asarray(value))}
        if isinstance(value, int):
            return int(value)
        if isinstance(value, float):
            if math.isfinite(value):
                return float(value)
            return {"__float__": "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")}
        if isinstance(value, bytes):
            return {"__bytes__": self.add_array(path, np.frombuffer(value, dtype=np.uint8))}
        if isinstance(value, tuple):
            return {"__tuple__": [self.encode(v, f"{path}[{i}]") for i, v in enumerate(value)]}
        if isinstance(value, list):
            return [self.encode(v, f"{path}[{i}]") for i, v in enumerate(value)]
        if isinstance(value, dict):
            if all(isinstance(k, str) and not k.startswith("__") for k in value):
                return {k: self.encode(v, f"{path}.{k}") for k, v in value.items()}
            return {
                "__dict__": [
                    [self.encode(k, f"{path}.key{i}"), self.encode(v, f"{path}[{k}]")]
                    for i, (k, v) in enumerate(value.items())
                ]
            }
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            return self._encode_dataclass(value, path)
        raise TypeError(f"{path}: cannot store a value of type {type(value).__name__}.")

    def _encode_dataclass(self, obj: Any, path: str) -> dict[str, Any]:
        name = type(obj).__name__
        if _REGISTRY.get(name) is not type(obj):
            raise TypeError(f"{path}: dataclass {name} is not registered; call codec.register_type({name}).")
        hook = _SIDE_FILE_HOOKS.get(name) if self.side_files else None
        nodes = hook(self, obj) if hook else {}
        hints = _hints(type(obj))
        out, unchecked = {}, []
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if not type_matches(value, hints.get(f.name, Any)):
                unchecked.append(f.name)  # stored as given; the reader must not reject what was saved
            if f.name in nodes:
                out[f.name] = nodes[f.name]
            else:
                out[f.name] = self.encode(value, f"{path}.{f.name}")
        node = {"__type__": name, "fields": out}
        if unchecked:
            node["unchecked"] = unchecked
        return node


def _png_rgb(rgb: np.ndarray) -> bytes | None:
    if not (isinstance(rgb, np.ndarray) and rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3):
        return None
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return buf.tobytes() if ok else None


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def camera_to_json(cam: _types.Camera) -> dict[str, Any]:
    """The human-readable camera.json: K (3x3, px), T_world_cam (4x4, camera-to-world), size."""
    return {
        "K": np.asarray(cam.K, dtype=np.float64).tolist(),
        "T_world_cam": np.asarray(cam.T_world_cam, dtype=np.float64).tolist(),
        "width": int(cam.width),
        "height": int(cam.height),
    }


def _hook_observation(enc: Encoder, obs: _types.Observation) -> dict[str, Any]:
    nodes: dict[str, Any] = {}
    png = _png_rgb(obs.rgb)
    if png is not None:
        nodes["rgb"] = {"__file__": enc.add_file("rgb.png", png), "format": "png-rgb8"}
    if isinstance(obs.depth, np.ndarray) and not obs.depth.dtype.hasobject:
        nodes["depth"] = {"__file__": enc.add_file("depth.npy", _npy(obs.depth)), "format": "npy",
                          "dtype": obs.depth.dtype.str, "shape": list(obs.depth.shape)}
    cam = obs.camera
    if (
        isinstance(cam, _types.Camera)
        and all(isinstance(m, np.ndarray) and m.dtype == np.float64 and np.isfinite(m).all()
                for m in (cam.K, cam.T_world_cam))
        and type(cam.width) is int and type(cam.height) is int
    ):
        data = json.dumps(camera_to_json(cam), indent=1).encode()
        nodes["camera"] = {"__file__": enc.add_file("camera.json", data), "format": "camera-json"}
    return nodes


def _hook_keypoints(enc: Encoder, kps: _types.Keypoints) -> dict[str, Any]:
    png = _png_rgb(kps.annotated_rgb)
    return {"annotated_rgb": {"__file__": enc.add_file("annotated.png", png), "format": "png-rgb8"}} if png else {}


def _hook_rollout(enc: Encoder, r: _types.Rollout) -> dict[str, Any]:
    if not (isinstance(r.video_mp4, bytes) and r.video_mp4):
        return {}
    name = enc.add_file(f"rollout_{int(r.index):02d}.mp4", r.video_mp4)
    nodes: dict[str, Any] = {"video_mp4": {"__file__": name, "format": "bytes"}}
    # Frames are stored as the mp4 only when decoding it reproduces them exactly; else raw (lossless).
    if isinstance(r.frames, np.ndarray) and (
        not enc.verify_video or _frames_match(r.video_mp4, r.frames)
    ):
        nodes["frames"] = {"__file__": name, "format": "mp4-frames"}
    return nodes


def _frames_match(data: bytes, frames: np.ndarray) -> bool:
    try:
        return np.array_equal(decode_mp4(data), frames)
    except ValueError:
        return False


def _hook_program(enc: Encoder, p: _types.ConstraintProgram) -> dict[str, Any]:
    if not isinstance(p.source, str):
        return {}
    return {"source": {"__file__": enc.add_file("program.py", p.source.encode("utf-8")), "format": "text"}}


_SIDE_FILE_HOOKS: dict[str, Callable[[Encoder, Any], dict[str, Any]]] = {
    "Observation": _hook_observation,
    "Keypoints": _hook_keypoints,
    "Rollout": _hook_rollout,
    "ConstraintProgram": _hook_program,
}


def encode(obj: Any, *, side_files: bool = True) -> tuple[Any, dict[str, np.ndarray], dict[str, bytes]]:
    """Encode a value; returns (JSON tree, arrays for the npz, side files by name)."""
    enc = Encoder(side_files=side_files)
    tree = enc.encode(obj)
    return tree, enc.arrays, enc.files


def fingerprint(obj: Any) -> str:
    """A sha256 over a value's full content (arrays included): equal values give equal fingerprints."""
    tree, arrays, _ = encode(obj, side_files=False)
    h = hashlib.sha256(json.dumps(tree, sort_keys=True, allow_nan=False).encode())
    for key in sorted(arrays):
        arr = np.ascontiguousarray(arrays[key])
        h.update(f"{key}|{arr.dtype.str}|{arr.shape}".encode())
        h.update(arr.tobytes())
    return "sha256:" + h.hexdigest()


# ----------------------------------------------------------------------------------------------
# Decoding
# ----------------------------------------------------------------------------------------------


class Decoder:
    """Rebuilds a value from its JSON tree, its arrays and its side files.

    Args:
        json_file: the name used in errors for the JSON tree (relative to the session).
        arrays: a callable key -> ndarray raising KeyError when missing, and the npz's name for errors.
        read_file: a callable side-file name -> bytes (raising FileNotFoundError).
    """

    def __init__(self, json_file: str, arrays: Callable[[str], np.ndarray], npz_file: str,
                 read_file: Callable[[str], bytes]) -> None:
        self.json_file, self.npz_file = json_file, npz_file
        self._arrays, self._read_file = arrays, read_file
        self._file_cache: dict[str, bytes] = {}

    def fail(self, path: str, message: str, file: str | None = None) -> SessionError:
        """The error to raise for ``path`` (in the JSON file unless ``file`` is given)."""
        return SessionError(file or self.json_file, path, message)

    def array(self, key: Any, path: str) -> np.ndarray:
        """The array stored under ``key``, referenced from ``path``."""
        if not isinstance(key, str):
            raise self.fail(path, f"expected an array key (string), got {type(key).__name__}")
        try:
            return self._arrays(key)
        except KeyError:
            raise self.fail(key, f"array missing (referenced by {path} in {self.json_file})", self.npz_file) from None

    def file(self, name: Any, path: str) -> bytes:
        """The bytes of side file ``name`` (read once), referenced from ``path``."""
        if not isinstance(name, str) or "/" in name or "\\" in name or name.startswith("."):
            raise self.fail(path, f"expected a side-file name in the same folder, got {name!r}")
        if name not in self._file_cache:
            try:
                self._file_cache[name] = self._read_file(name)
            except FileNotFoundError:
                raise self.fail(path, f"side file {name} is missing") from None
        return self._file_cache[name]

    def decode(self, node: Any, path: str = "value") -> Any:
        """The value of a JSON tree node at ``path``, its dataclass fields checked against their annotations."""
        if node is None or isinstance(node, (bool, str, int, float)):
            return node
        if isinstance(node, list):
            return [self.decode(v, f"{path}[{i}]") for i, v in enumerate(node)]
        if not isinstance(node, dict):
            raise self.fail(path, f"unexpected JSON value of type {type(node).__name__}")
        if "__ndarray__" in node:
            arr = self.array(node["__ndarray__"], path)
            if node.get("dtype") != arr.dtype.str or node.get("shape") != list(arr.shape):
                raise self.fail(
                    path, f"array {node['__ndarray__']} has dtype {arr.dtype.str} shape {list(arr.shape)}; "
                    f"expected dtype {node.get('dtype')} shape {node.get('shape')}", self.npz_file)
            return arr
        if "__npscalar__" in node:
            return self.array(node["__npscalar__"], path)[()]
        if "__bytes__" in node:
            return self.array(node["__bytes__"], path).tobytes()
        if "__tuple__" in node:
            items = node["__tuple__"]
            if not isinstance(items, list):
                raise self.fail(path, "expected a list under __tuple__")
            return tuple(self.decode(v, f"{path}[{i}]") for i, v in enumerate(items))
        if "__float__" in node:
            names = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}
            if node["__float__"] not in names:
                raise self.fail(path, f"expected one of {list(names)}, got {node['__float__']!r}")
            return names[node["__float__"]]
        if "__dict__" in node:
            pairs = node["__dict__"]
            if not isinstance(pairs, list) or not all(isinstance(p, list) and len(p) == 2 for p in pairs):
                raise self.fail(path, "expected a list of [key, value] pairs under __dict__")
            return {self.decode(k, f"{path}.key{i}"): self.decode(v, f"{path}[{i}]") for i, (k, v) in enumerate(pairs)}
        if "__file__" in node:
            return self._decode_file(node, path)
        if "__type__" in node:
            return self._decode_dataclass(node, path)
        return {k: self.decode(v, f"{path}.{k}") for k, v in node.items()}

    def _decode_file(self, node: dict[str, Any], path: str) -> Any:
        data, fmt = self.file(node["__file__"], path), node.get("format")
        name = node["__file__"]
        try:
            if fmt == "bytes":
                return data
            if fmt == "text":
                return data.decode("utf-8")
            if fmt == "npy":
                return consistency.checked_npy(np.load(io.BytesIO(data), allow_pickle=False), node, self.json_file)
            if fmt == "png-rgb8":
                bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise ValueError("not a readable PNG")
                return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            if fmt == "mp4-frames":
                return decode_mp4(data)
            if fmt == "camera-json":
                d = json.loads(data)
                return _types.Camera(K=np.array(d["K"], dtype=np.float64),
                                     T_world_cam=np.array(d["T_world_cam"], dtype=np.float64),
                                     width=d["width"], height=d["height"])
        except (ValueError, KeyError, TypeError) as e:
            raise SessionError(str(Path(self.json_file).parent / name), path, f"could not read as {fmt}: {e}") from None
        raise self.fail(path, f"unknown side-file format {fmt!r}")

    def _decode_dataclass(self, node: dict[str, Any], path: str) -> Any:
        name = node["__type__"]
        cls = _REGISTRY.get(name) if isinstance(name, str) else None
        if cls is None:
            raise self.fail(path, f"unknown type {name!r}; expected one of {sorted(_REGISTRY)}")
        raw = node.get("fields")
        if not isinstance(raw, dict):
            raise self.fail(f"{path}.fields", "expected an object of field values")
        hints = _hints(cls)
        unchecked = node.get("unchecked", [])
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            fpath = f"{path}.{f.name}"
            if f.name not in raw:
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    raise self.fail(fpath, f"required field of {name} is missing")
                continue
            value = self.decode(raw[f.name], fpath)
            if f.name not in unchecked and not type_matches(value, hints.get(f.name, Any)):
                raise self.fail(fpath, f"expected {_hint_name(hints.get(f.name))}, got {type(value).__name__}")
            values[f.name] = value
        unknown = set(raw) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise self.fail(f"{path}.{sorted(unknown)[0]}", f"unknown field of {name}")
        try:
            obj = cls(**values)
        except (TypeError, ValueError) as e:
            raise self.fail(path, f"{name} rejected the stored values: {e}") from None
        for fname, message in consistency.value_problems(obj):
            ref = raw.get(fname)
            side = ref.get("__file__") if isinstance(ref, dict) else None
            where = str(Path(self.json_file).parent / side) if isinstance(side, str) else self.json_file
            raise self.fail(f"{path}.{fname}", message, where)
        return obj


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def type_matches(value: Any, hint: Any) -> bool:
    """Whether a decoded value fits a field annotation (ints are accepted for floats)."""
    if hint is Any or hint is None and value is None:
        return True
    if hint is type(None):
        return value is None
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(type_matches(value, a) for a in typing.get_args(hint))
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(type_matches(v, args[0]) for v in value)
        return len(args) == len(value) and all(type_matches(v, a) for v, a in zip(value, args))
    if origin in (dict, list):
        if not isinstance(value, origin):
            return False
        args = typing.get_args(hint)
        if origin is list:
            return not args or all(type_matches(v, args[0]) for v in value)
        return not args or all(type_matches(k, args[0]) and type_matches(v, args[1]) for k, v in value.items())
    if hint is float:
        return isinstance(value, (float, int, np.floating, np.integer)) and not isinstance(value, (bool, np.bool_))
    if hint is int:
        return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if hint is bool:
        return isinstance(value, (bool, np.bool_))
    if isinstance(hint, type):
        return isinstance(value, hint)
    return True


def _hint_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("numpy.", "np.")


# ----------------------------------------------------------------------------------------------
# Equality
# ----------------------------------------------------------------------------------------------


def outputs_equal(a: Any, b: Any) -> bool:
    """Deep equality: same types, dataclasses field by field, arrays by dtype, shape and values (nan == nan)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        if a.dtype != b.dtype or a.shape != b.shape:
            return False
        if a.dtype.kind in "fc":
            return bool(np.array_equal(a, b, equal_nan=True))
        return bool(np.array_equal(a, b))
    if dataclasses.is_dataclass(a):
        return all(outputs_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(outputs_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return list(a.keys()) == list(b.keys()) and all(outputs_equal(a[k], b[k]) for k in a)
    if isinstance(a, (float, np.floating)) and math.isnan(a):
        return bool(math.isnan(b))
    return bool(a == b)
