"""What a constraint program may name: the single source of truth for the validator and the worker.

This module imports nothing: the sandbox worker imports it flat from this folder before any untrusted
code, the validator (`pipeline.constraints.validate`) by its full module path.
"""

# numpy functions and constants reachable as `np.<name>`.
NUMPY_FUNCTIONS: frozenset[str] = frozenset(
    """
    abs absolute add all amax amin any arange arccos arcsin arctan arctan2 argmax argmin around array
    asarray ceil clip concatenate cos cosh cross cumsum deg2rad degrees diff divide dot expand_dims exp
    eye fabs float32 float64 floor full full_like hstack hypot inner int32 int64 isclose isfinite isnan
    linspace log log10 log2 logical_and logical_not logical_or matmul max maximum mean median min minimum
    multiply negative ones ones_like outer power prod rad2deg radians reshape round sign sin sinh sort
    sqrt square squeeze stack std subtract sum tan tanh trace transpose var vstack where zeros zeros_like
    """.split()
)
NUMPY_CONSTANTS: frozenset[str] = frozenset({"pi", "e", "inf", "nan", "newaxis"})
NUMPY_LINALG: frozenset[str] = frozenset({"norm", "det", "inv", "solve"})

# Attributes allowed on values (arrays, lists, numbers). Everything else is refused, which keeps
# file and memory access (`tofile`, `dump`, `dumps`, `ctypes`, `base`, `data`) and string formatting
# (`format`, `format_map`) out of reach.
VALUE_ATTRIBUTES: frozenset[str] = frozenset(
    """
    T shape ndim size real imag sum mean min max prod std var any all argmin argmax dot copy reshape
    flatten ravel item astype clip round cumsum transpose squeeze append
    """.split()
)

# Builtins a program may call. No getattr/open/exec/eval/compile/globals/type/...
SAFE_BUILTINS: frozenset[str] = frozenset(
    "abs min max float int len range sum round bool enumerate zip list tuple all any sorted reversed pow".split()
)

GRASP_HELPER = "get_grasping_cost_by_keypoint_idx"

# Names that are refused with a specific explanation (anything else unknown is "not allowed").
EXPLAINED_NAMES: dict[str, str] = {
    "open": "file access is not allowed",
    "getattr": "dynamic attribute access is not allowed",
    "setattr": "dynamic attribute access is not allowed",
    "delattr": "dynamic attribute access is not allowed",
    "hasattr": "dynamic attribute access is not allowed",
    "exec": "exec/eval/compile are not allowed",
    "eval": "exec/eval/compile are not allowed",
    "compile": "exec/eval/compile are not allowed",
    "globals": "globals/locals/vars are not allowed",
    "locals": "globals/locals/vars are not allowed",
    "vars": "globals/locals/vars are not allowed",
    "input": "input is not allowed",
    "print": "print is not allowed (return the cost instead)",
    "type": "type introspection is not allowed",
    "object": "type introspection is not allowed",
    "super": "type introspection is not allowed",
    "numpy": "use `np`, the only name for numpy",
    "os": "process and file access is not allowed",
    "sys": "process and file access is not allowed",
}

EXPLAINED_NUMPY: dict[str, str] = {
    name: "numpy file and pickle I/O is not allowed"
    for name in "load save savez savez_compressed savetxt loadtxt genfromtxt fromfile tofile memmap lib "
    "fromregex frombuffer DataSource ctypeslib".split()
}
