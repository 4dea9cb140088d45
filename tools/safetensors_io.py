"""Minimal pure-Python safetensors writer/reader (no `safetensors` package).

File layout:
    8 bytes   little-endian uint64 N (header length)
    N bytes   UTF-8 JSON header, padded with trailing spaces so 8 + N % 8 == 0
              {"__metadata__": {str: str},            (optional, written first)
               name: {"dtype": "F32"|"F64"|"I64"|"BOOL"|"U8",
                      "shape": [...],
                      "data_offsets": [begin, end]}, ...}
    data      raw little-endian tensor bytes; offsets are relative to the start
              of this buffer; tensors are stored contiguously, in header order,
              with no gaps. BOOL is one byte per element (0 or 1).

save(path, tensors, metadata=None)  tensors: dict name -> torch.Tensor | numpy array
load(path) -> dict name -> numpy array
load_with_metadata(path) -> (dict name -> numpy array, dict str -> str)
"""

import json
import struct

import numpy as np

# numpy dtype (little-endian) <-> safetensors dtype string
_NP_TO_ST = {
    np.dtype("<f4"): "F32",
    np.dtype("<f8"): "F64",
    np.dtype("<i8"): "I64",
    np.dtype("bool"): "BOOL",
    np.dtype("u1"): "U8",
}
_ST_TO_NP = {
    "F32": np.dtype("<f4"),
    "F64": np.dtype("<f8"),
    "I64": np.dtype("<i8"),
    "BOOL": np.dtype("u1"),  # decoded to bool after validation
    "U8": np.dtype("u1"),
}


def _to_numpy(value):
    """torch.Tensor or array-like -> contiguous little-endian numpy array."""
    if hasattr(value, "detach"):  # torch.Tensor, without importing torch
        value = value.detach().cpu().contiguous().numpy()
    arr = np.asarray(value)
    if not arr.flags.c_contiguous:
        arr = arr.copy(order="C")  # (np.ascontiguousarray would turn 0-d into 1-d)
    if arr.dtype == np.bool_:
        return arr, "BOOL"
    key = arr.dtype.newbyteorder("<") if arr.dtype.itemsize > 1 else arr.dtype
    if key not in _NP_TO_ST:
        raise TypeError(f"unsupported dtype {arr.dtype}")
    arr = arr.astype(key, copy=False)
    return arr, _NP_TO_ST[key]


def save(path, tensors, metadata=None):
    header = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    chunks = []
    offset = 0
    for name, value in tensors.items():
        if name == "__metadata__":
            raise ValueError("'__metadata__' is reserved")
        arr, st_dtype = _to_numpy(value)
        if st_dtype == "BOOL":
            raw = arr.astype(np.uint8).tobytes()
        else:
            raw = arr.tobytes()
        header[name] = {
            "dtype": st_dtype,
            "shape": [int(s) for s in arr.shape],
            "data_offsets": [offset, offset + len(raw)],
        }
        chunks.append(raw)
        offset += len(raw)
    hbytes = json.dumps(header, separators=(",", ":")).encode("utf-8")
    hbytes += b" " * ((-(8 + len(hbytes))) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(hbytes)))
        f.write(hbytes)
        for raw in chunks:
            f.write(raw)


def load_with_metadata(path):
    with open(path, "rb") as f:
        blob = f.read()
    if len(blob) < 8:
        raise ValueError("file too short")
    (n,) = struct.unpack("<Q", blob[:8])
    if 8 + n > len(blob):
        raise ValueError("header length exceeds file size")
    header = json.loads(blob[8:8 + n].decode("utf-8"))
    data = memoryview(blob)[8 + n:]
    metadata = header.pop("__metadata__", {}) or {}
    out = {}
    expected_begin = 0
    # Validate: contiguous, in header order, no gaps, covers the whole buffer.
    for name, info in header.items():
        st_dtype = info["dtype"]
        if st_dtype not in _ST_TO_NP:
            raise ValueError(f"{name}: unsupported dtype {st_dtype}")
        dt = _ST_TO_NP[st_dtype]
        shape = tuple(int(s) for s in info["shape"])
        begin, end = (int(v) for v in info["data_offsets"])
        count = int(np.prod(shape, dtype=np.int64)) if shape else 1
        if begin != expected_begin:
            raise ValueError(f"{name}: gap or overlap (begin {begin}, expected {expected_begin})")
        if end - begin != count * dt.itemsize or end > len(data):
            raise ValueError(f"{name}: bad data_offsets {begin},{end} for shape {shape}")
        arr = np.frombuffer(data[begin:end], dtype=dt).reshape(shape).copy()
        if st_dtype == "BOOL":
            if arr.size and arr.max() > 1:
                raise ValueError(f"{name}: BOOL byte not 0/1")
            arr = arr.astype(np.bool_)
        out[name] = arr
        expected_begin = end
    if expected_begin != len(data):
        raise ValueError(f"trailing bytes in data buffer ({len(data) - expected_begin})")
    return out, metadata


def load(path):
    return load_with_metadata(path)[0]
