"""The record format: every protobuf message of a GAPS recording, defined in this one place.

The messages are built from descriptors in code (no generated files, no protoc): the table
`MESSAGES` below is the schema. `docs/recording-format.md` describes every topic and field.

Arrays are `Array {dtype, shape, data}`: numpy's dtype string (always little-endian or
byte-order free), the shape, and the raw C-order bytes. That is exact and the fastest
encoding measured (see ../shared/REFERENCE.md); scalars are plain numeric fields so that
generic MCAP viewers can plot them.

Format versioning: `FORMAT_VERSION` is written in the `gaps.format` metadata record and in
`RunStarted.format_version`. Readers accept every version up to their own and refuse newer
ones. Adding fields or topics keeps the version (protobuf ignores unknown fields); changing
the meaning of a field or removing one increments it.
"""

from __future__ import annotations

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

FORMAT_VERSION = 1
PACKAGE = "gaps.record.v1"
PROFILE = "gaps"  # MCAP header profile

_F = descriptor_pb2.FieldDescriptorProto
_SCALARS = {
    "double": _F.TYPE_DOUBLE,
    "int64": _F.TYPE_INT64,
    "uint64": _F.TYPE_UINT64,
    "uint32": _F.TYPE_UINT32,
    "bool": _F.TYPE_BOOL,
    "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}

# message name -> [(field name, type), ...]; field numbers follow the order (never reorder:
# append new fields at the end). "repeated T" for repeated fields; other names are messages.
MESSAGES: dict[str, list[tuple[str, str]]] = {
    "Array": [("dtype", "string"), ("shape", "repeated uint64"), ("data", "bytes")],
    "NamedArray": [("name", "string"), ("array", "Array")],
    "Partition": [
        ("state_dim", "uint32"), ("n_regions", "uint32"),
        ("axis", "Array"), ("threshold", "Array"), ("left", "Array"), ("right", "Array"),
        ("region", "Array"), ("low", "Array"), ("high", "Array"),
    ],
    "RunStarted": [
        ("format_version", "uint32"), ("config_json", "string"), ("env_name", "string"),
        ("algo", "string"), ("seed", "uint64"), ("state_dim", "uint32"), ("action_dim", "uint32"),
        ("discrete_actions", "uint32"), ("policy_kind", "string"), ("base_family", "string"),
        ("params_per_region", "uint32"), ("sigma", "double"), ("initial_params", "Array"),
        ("partition", "Partition"), ("split_test_json", "string"), ("record_dtype", "string"),
        ("record_batches", "string"),
    ],
    "IterationScalars": [
        ("iteration", "uint64"), ("epoch", "uint64"), ("J", "double"), ("J_stderr", "double"),
        ("grad_norm", "double"), ("convergence_statistic", "double"), ("n_regions_before", "uint32"),
        ("n_regions_after", "uint32"), ("n_params_before", "uint32"), ("n_params_after", "uint32"),
        ("step_size", "double"), ("seed_spawn_key", "repeated uint64"),
    ],
    "IterationBatch": [
        ("iteration", "uint64"), ("states", "Array"), ("actions", "Array"), ("rewards", "Array"),
        ("alive", "Array"), ("regions", "Array"),
    ],
    "IterationGradient": [
        ("iteration", "uint64"), ("grad_mean", "Array"), ("grad_per_trajectory", "Array"),
        ("baseline", "Array"),
    ],
    "IterationUpdate": [
        ("iteration", "uint64"), ("params_before", "Array"), ("grad_applied", "Array"),
        ("params_after", "Array"), ("optimizer_state", "repeated NamedArray"),
    ],
    "SplitSearch": [
        ("iteration", "uint64"), ("epoch", "uint64"), ("attempt", "uint32"), ("region_rank", "uint32"),
        ("region", "uint32"), ("axis", "uint32"), ("region_variance", "double"), ("found", "bool"),
        ("chosen", "int64"), ("threshold", "double"), ("n_candidates", "uint32"), ("n_valid", "uint32"),
        ("alpha", "double"), ("candidates_setting", "uint32"), ("min_angles", "uint32"),
        ("candidate_steps", "Array"), ("thresholds", "Array"), ("n_angles", "Array"),
        ("resultant_length", "Array"), ("rayleigh_statistic", "Array"), ("rayleigh_p", "Array"),
        ("mean_angle", "Array"), ("ci_low", "Array"), ("ci_high", "Array"), ("norm_left", "Array"),
        ("norm_right", "Array"), ("valid", "Array"), ("grad_left", "Array"), ("grad_right", "Array"),
        ("chosen_angles", "Array"),
        # issue 11, part 4 (absent from older records)
        ("split_test", "string"), ("correction", "string"), ("angle_p", "Array"), ("n_left", "Array"),
        ("n_right", "Array"), ("inner_product", "Array"), ("inner_product_se", "Array"),
        ("inner_product_p", "Array"), ("p_adjusted", "Array"),
        # issue 22: pooled searches (--split-window > 1); absent from single-batch searches
        ("pooled_iterations", "Array"), ("pool_ess", "double"), ("window_ess", "Array"), ("log_weights", "Array"),
        ("batch_ess", "Array"),
    ],
    "SplitApplied": [
        ("iteration", "uint64"), ("new_epoch", "uint64"), ("region", "uint32"), ("new_region", "uint32"),
        ("axis", "uint32"), ("threshold", "double"), ("partition", "Partition"),
        ("params_replicated", "Array"), ("grad_left", "Array"), ("grad_right", "Array"),
    ],
    "PartitionSnapshot": [
        ("first_iteration", "uint64"), ("epoch", "uint64"), ("partition", "Partition"), ("theta", "Array"),
    ],
    "RunFinished": [
        ("reason", "string"), ("iterations", "uint64"), ("n_splits", "uint64"),
        ("expansion_stopped", "string"), ("final_J", "double"), ("message", "string"),
        ("final_params", "Array"), ("partition", "Partition"),
    ],
    "RunEvaluation": [
        ("iterations", "uint64"), ("episodes", "uint64"), ("seed", "uint64"), ("seed_spawn_key", "repeated uint64"),
        ("J", "double"), ("J_stderr", "double"), ("ci95_low", "double"), ("ci95_high", "double"),
    ],
    "WallClock": [
        ("event", "string"), ("iteration", "int64"), ("unix_time_ns", "uint64"), ("elapsed_s", "double"),
    ],
}

# topic -> message type: one topic per kind of record.
TOPICS: dict[str, str] = {
    "/run/started": "RunStarted",
    "/partition": "PartitionSnapshot",
    "/split/search": "SplitSearch",
    "/split/batch": "IterationBatch",
    "/split/applied": "SplitApplied",
    "/iteration/scalars": "IterationScalars",
    "/iteration/batch": "IterationBatch",
    "/iteration/gradient": "IterationGradient",
    "/iteration/update": "IterationUpdate",
    "/run/evaluation": "RunEvaluation",
    "/run/finished": "RunFinished",
    "/run/wall_clock": "WallClock",
}
WALL_CLOCK_TOPIC = "/run/wall_clock"  # the only topic whose content depends on the clock
ITERATION_TOPICS = ("/iteration/scalars", "/iteration/batch", "/iteration/gradient", "/iteration/update")
# An iteration is complete when these are recorded; /iteration/batch is optional (--record-batches).
REQUIRED_ITERATION_TOPICS = ("/iteration/scalars", "/iteration/gradient", "/iteration/update")
NS_PER_ITERATION = 1_000_000_000


def record_identity(start_unix_ns: int) -> str:
    """Which record this is: the wall-clock time of its run's start (the `/run/wall_clock` "start"
    message), which no other run shares and `gaps resume` copies unchanged into the continued record."""
    return f"started {int(start_unix_ns)}"


def log_time(iteration: int) -> int:
    """Deterministic MCAP log_time: 0 for the run's start, (k + 1) s for iteration k."""
    return (iteration + 1) * NS_PER_ITERATION


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(name="gaps_record_v1.proto", package=PACKAGE, syntax="proto3")
    for name, fields in MESSAGES.items():
        msg = fd.message_type.add(name=name)
        for number, (field_name, kind) in enumerate(fields, start=1):
            repeated = kind.startswith("repeated ")
            kind = kind.removeprefix("repeated ")
            f = msg.field.add(name=field_name, number=number, json_name=field_name)
            f.label = _F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL
            if kind in _SCALARS:
                f.type = _SCALARS[kind]
            else:
                f.type, f.type_name = _F.TYPE_MESSAGE, f".{PACKAGE}.{kind}"
    return fd


_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_file_descriptor())
CLASSES = {name: message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{PACKAGE}.{name}")) for name in MESSAGES}

# numpy dtypes a record may hold; anything else is refused when reading.
ALLOWED_DTYPES = {"<f8", "<f4", "<i8", "<i4", "<u8", "<u4", "|b1", "|u1"}
MAX_ARRAY_BYTES = 1 << 31  # 2 GiB: no single array of a sane run comes near it
MAX_DIMS = 8


class FormatError(ValueError):
    """A record that does not follow the format; the message says what and where."""


def _recordable(a, dtype: str | None) -> np.ndarray:
    a = np.asarray(a)  # tobytes() below is C order whatever the layout
    if dtype is not None and a.dtype.str != dtype:
        a = a.astype(dtype)
    if a.dtype.str in ALLOWED_DTYPES:  # little-endian or byte-order free (the common case: no copy)
        return a
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    if a.dtype.str not in ALLOWED_DTYPES:
        raise FormatError(f"dtype {a.dtype.str} cannot be recorded")
    return a


def encode_array(a: np.ndarray, dtype: str | None = None) -> "CLASSES['Array']":
    """An Array message holding `a` exactly (or cast to `dtype`, e.g. '<f4')."""
    a = _recordable(a, dtype)
    return CLASSES["Array"](dtype=a.dtype.str, shape=a.shape, data=a.tobytes())


def set_array(field, a: np.ndarray, dtype: str | None = None) -> None:
    """Fill the Array field `field` of a message (e.g. `msg.states`) as encode_array would, in place
    (the same bytes, without copying a finished Array message into its parent)."""
    if type(a) is not np.ndarray or (dtype is not None and a.dtype.str != dtype) or a.dtype.str not in ALLOWED_DTYPES:
        a = _recordable(a, dtype)  # (the common case, a recordable array as it is, skips this)
    field.dtype = a.dtype.str
    field.shape.extend(a.shape)
    field.data = a.tobytes()


def index_dtype(a: np.ndarray) -> str:
    """The narrowest recordable dtype that holds every value of the integer array `a` exactly."""
    if a.size == 0 or a.min() < 0:
        return "<i8"
    top = int(a.max())
    return "|u1" if top <= 0xFF else ("<u4" if top <= 0xFFFFFFFF else "<i8")


def decode_array(msg, where: str = "array") -> np.ndarray:
    """The numpy array of an Array message; validated before anything is allocated."""
    if msg.dtype not in ALLOWED_DTYPES:
        raise FormatError(f"{where}: dtype {msg.dtype!r} is not allowed")
    shape = tuple(int(s) for s in msg.shape)
    if len(shape) > MAX_DIMS:
        raise FormatError(f"{where}: {len(shape)} dimensions")
    itemsize = np.dtype(msg.dtype).itemsize
    count = 1
    for s in shape:
        count *= s
        if count * itemsize > MAX_ARRAY_BYTES:
            raise FormatError(f"{where}: declared shape {shape} exceeds {MAX_ARRAY_BYTES} bytes")
    if count * itemsize != len(msg.data):
        raise FormatError(f"{where}: shape {shape} of {msg.dtype} needs {count * itemsize} bytes, has {len(msg.data)}")
    # frombuffer shares the message's bytes (read-only); copy so callers own their arrays.
    return np.frombuffer(msg.data, dtype=msg.dtype, count=count).reshape(shape).copy()
